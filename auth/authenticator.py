"""The ZAP handler of the servers (backend, fleet): CURVE clients admitted per socket by the allow-lists of
the roles that socket serves, bound to the identity their key file names, revoked while running.

ZeroMQ asks the context's ZAP handler (RFC 27, `inproc://zeromq.zap.01`) once per connection, at the
handshake, with the socket's ZAP domain and the client's public key. This handler answers from the
allow-list folders (`allowlist`): the domain names the roles it admits (frames: sensors; skeletons:
consumers; ...), the key's file name becomes the connection's User-Id and its role and key go into the
connection's metadata, so every message received carries who sent it (`identify`). The folders are
re-read every `reload_s`; a key removed then is refused at its next handshake, its messages are refused
from then on (`identify` says None), and its open connections are closed: ZeroMQ has no call that drops
one peer of a bound socket, so the handler shuts down the TCP connection a message of that key came in
on (its `ZMQ_SRCFD`); libzmq then ends the session, and the client's reconnect meets the refusal.
Refusals are logged once per interval with a count; failed handshakes on the bound sockets are watched
too (`watch`). The sensor never runs this; the wire side is `edgepose.proto.security`.
"""
import logging
import os
import socket
import threading
import time
from typing import Any, Dict, Optional, Tuple

import zmq
from edgepose.proto import keys
from edgepose.proto.security import SocketSecurity
from zmq.utils import z85

from . import allowlist

log = logging.getLogger(__name__)


# The two kinds of refusal, each logged at most once per interval: (kind, message template).
KEY_REFUSED = "refused a client whose key is not in the allow-list of a role this socket serves: %s%s; if " \
              "it belongs, file its NAME.key under the role (`edgepose keys allow ROLE NAME KEY`)"
HANDSHAKE_REFUSED = "refused a client that failed the CURVE handshake (no CURVE, or not this server's public " \
                    "key): %s%s"


class _DenialLog:
    """Refusals as one warning per interval and kind (with the count since the last one): a scanner or a
    misconfigured sensor retrying every 100 ms must not flood the journal, but must show."""

    def __init__(self, what: str, interval_s: float) -> None:
        self.what = what
        self.interval_s = interval_s
        self.denied = 0
        self._last = {}  # type: Dict[str, float]
        self._unlogged = {}  # type: Dict[str, int]

    def refused(self, kind: str, detail: str) -> None:
        """Count a refused client; log it with `kind`'s template unless that kind was logged this interval."""
        self.denied += 1
        now = time.monotonic()
        last = self._last.get(kind)
        if last is None or now - last >= self.interval_s:
            unlogged = self._unlogged.get(kind, 0)
            extra = " (+%d more refused since the last report)" % unlogged if unlogged else ""
            log.warning("%s: " + kind, self.what, detail, extra)
            self._last[kind], self._unlogged[kind] = now, 0
        else:
            self._unlogged[kind] = self._unlogged.get(kind, 0) + 1


ZAP_ENDPOINT = "inproc://zeromq.zap.01"
# (role, identity) of a connection, as `Authenticator.identify` gives it.
Identity = Tuple[str, str]


def _metadata(properties: Dict[bytes, bytes]) -> bytes:
    """ZMTP property encoding of a ZAP reply's metadata: name length (1 byte), name, value length (4), value."""
    return b"".join(bytes([len(name)]) + name + len(value).to_bytes(4, "big") + value
                    for name, value in properties.items())


def _socket_copy(fd: int) -> socket.socket:
    """A socket object on a duplicate of file descriptor `fd` (closing it leaves `fd` open); the duplicate is
    closed again when `fd` is not a socket (OSError)."""
    copy = os.dup(fd)
    try:
        return socket.socket(fileno=copy)
    except OSError:
        os.close(copy)
        raise


def _peer(fd: int) -> Optional[Any]:
    """The remote address of the TCP connection on file descriptor `fd` (a duplicate is asked), or None."""
    try:
        with _socket_copy(fd) as conn:
            return conn.getpeername()
    except OSError:
        return None


class Authenticator:
    """The ZAP handler of one zmq context (its own thread): admits a CURVE client on a socket of ZAP domain D
    when its key is filed under one of `domains[D]`'s roles (`folders`: role -> folder of NAME.key files).

    `identify(frame)` is the (role, identity) a received message came from while its key stays allowed.
    Counters: `denied` (refused handshakes), `revoked` (connections closed after their key was removed).
    `stop()` before the context is terminated.
    """

    def __init__(self, context: zmq.Context, folders: Dict[str, str], domains: Dict[str, Tuple[str, ...]], what: str,
                 log_interval_s: float = 5.0, reload_s: float = 1.0):
        for role, folder in folders.items():
            if not os.path.isdir(folder):
                raise keys.KeyFileError("%s: allow-list folder %s (role %s) %s: create it and put the clients' "
                                        "NAME.key files in it" % (what, folder, role, allowlist.not_a_folder(folder)))
        if not reload_s > 0:
            raise ValueError("%s: allow-list reload interval %r must be > 0 seconds (such as 1)" % (what, reload_s))
        self.folders, self.domains, self.what = dict(folders), dict(domains), what
        self.reload_s = reload_s
        self.revoked = 0
        self._log = _DenialLog(what, log_interval_s)
        self._signatures = {}  # type: Dict[str, allowlist.Signature]
        self._loaded = {}  # type: allowlist.Keys
        self._connections = {}  # type: Dict[int, Tuple[str, str, str, Any]]  # fd -> role, name, key, peer
        self._lock = threading.Lock()
        self._reload(initial=True)
        self._zap = context.socket(zmq.REP)
        self._zap.setsockopt(zmq.LINGER, 0)
        self._zap.bind(ZAP_ENDPOINT)
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="zap-handler", daemon=True)
        self._thread.start()

    @property
    def denied(self) -> int:
        return self._log.denied

    def allowed(self, role: str) -> Dict[str, str]:
        """{Z85 public key: identity} of `role` as last read."""
        return dict(self._loaded.get(role, {}))

    # --- the ZAP thread --------------------------------------------------------------------------------------

    def _serve(self) -> None:
        next_reload = time.monotonic() + self.reload_s
        while not self._stopping.is_set():
            if self._zap.poll(min(200, int(self.reload_s * 1000) + 1)):
                self._answer(self._zap.recv_multipart())
            if time.monotonic() >= next_reload:
                next_reload = time.monotonic() + self.reload_s
                self._reload()
        self._zap.close(0)

    def _answer(self, request: list) -> None:
        """One ZAP request: [version, request id, domain, address, routing id, mechanism, credentials...]."""
        if len(request) < 6:  # not a ZAP request (libzmq never sends one): refused, and the REP answers
            self._zap.send_multipart([b"1.0", request[1] if len(request) > 1 else b"", b"500", b"bad request", b"", b""])
            return
        version, request_id, domain, address, mechanism = (request[0], request[1], request[2], request[3],
                                                           request[5])
        roles = self.domains.get(domain.decode("utf-8", "replace"), ())
        found = None
        public = ""
        if mechanism == b"CURVE" and len(request) == 7 and len(request[6]) == 32:
            public = z85.encode(request[6]).decode("ascii")
            found = allowlist.identity(self._loaded, roles, public)
        if found is None:
            self._log.refused(KEY_REFUSED, "domain=%s address=%s mechanism=%s client_key=%s" % (
                domain.decode("utf-8", "replace"), address.decode("utf-8", "replace"),
                mechanism.decode("utf-8", "replace"), public or "-"))
            self._zap.send_multipart([version, request_id, b"400", b"not allowed", b"", b""])
            return
        role, name = found
        self._zap.send_multipart([version, request_id, b"200", b"OK", name.encode("utf-8"), _metadata(
            {b"Role": role.encode("ascii"), b"Key": public.encode("ascii")})])

    def _reload(self, initial: bool = False) -> None:
        """Re-read the folders that changed; close the connections of keys no longer allowed."""
        changed = False
        for role, folder in self.folders.items():
            sig = allowlist.signature(folder)
            if initial or sig != self._signatures.get(role):
                self._signatures[role] = sig
                self._loaded = dict(self._loaded, **{role: allowlist.load_folder(folder, role)})
                changed = True
                count = len(self._loaded[role])
                (log.info if count or not initial else log.warning)(
                    "%s: %d allowed %s key(s) in %s", self.what, count, role, folder)
        if changed and not initial:
            self._close_revoked()

    def _close_revoked(self) -> None:
        with self._lock:
            gone = {fd: entry for fd, entry in self._connections.items()
                    if self._loaded.get(entry[0], {}).get(entry[2]) != entry[1]}
            for fd in gone:
                del self._connections[fd]
        for fd, (role, name, _, peer) in gone.items():
            if peer is None or _peer(fd) != peer:
                continue  # that connection ended already (its descriptor may be another's by now)
            try:
                with _socket_copy(fd) as conn:
                    conn.shutdown(socket.SHUT_RDWR)
            except OSError:
                continue
            self.revoked += 1
            log.warning("%s: %s key %s was removed from the allow-list: closed its connection from %s",
                        self.what, role, name, peer)

    # --- the sockets' threads --------------------------------------------------------------------------------

    def identify(self, frame: zmq.Frame) -> Optional[Identity]:
        """(role, identity) of the client that sent `frame` (received with copy=False) while its key is still
        filed under that identity; None for a key removed since its handshake (the message must be refused)."""
        try:
            name, role, public = frame.get("User-Id"), frame.get("Role"), frame.get("Key")
            fd = frame.get(zmq.SRCFD)
        except zmq.ZMQError:
            return None  # no ZAP metadata: not a connection this handler admitted
        if self._loaded.get(role, {}).get(public) != name:
            return None
        entry = self._connections.get(fd)
        if entry is None or entry[:3] != (role, name, public):
            with self._lock:
                self._connections[fd] = (role, name, public, _peer(fd))
        return role, name

    def watch(self, *sockets: zmq.Socket) -> None:
        """Also log (in the same once-per-interval lines) clients of these bound CURVE server sockets whose
        handshake fails before the allow-list is asked: no CURVE at all, or not this server's public key.
        A socket monitor per socket, read by one thread; call once, after binding."""
        from zmq.utils.monitor import recv_monitor_message

        events = zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
        monitors = {sock.get_monitor_socket(events): (sock, sock.getsockopt_string(zmq.LAST_ENDPOINT))
                    for sock in sockets}
        self._watching = threading.Event()

        def run() -> None:
            poller = zmq.Poller()
            for monitor in monitors:
                poller.register(monitor, zmq.POLLIN)
            while not self._watching.is_set():
                for monitor, _ in poller.poll(200):
                    event = recv_monitor_message(monitor)
                    self._log.refused(HANDSHAKE_REFUSED, "on %s (zmq event %d, %s)" % (
                        monitors[monitor][1], event["event"], event["value"]))
            for monitor in monitors:
                monitor.close(0)

        self._watched = sockets
        self._watcher = threading.Thread(target=run, name="curve-handshake-log", daemon=True)
        self._watcher.start()

    def stop(self) -> None:
        """Stop the ZAP handler (and the handshake watcher); before the sockets and context close."""
        if getattr(self, "_watcher", None) is not None:
            self._watching.set()
            self._watcher.join()
            self._watcher = None
            for sock in self._watched:
                sock.disable_monitor()
        self._stopping.set()
        self._thread.join()


def start_authenticator(context: zmq.Context, security: SocketSecurity, allowed_dir: Optional[str], what: str,
                        log_interval_s: float = 5.0, reload_s: float = 1.0) -> Optional[Authenticator]:
    """The backend context's Authenticator over the role layout of `allowed_dir` (`allowlist.role_folders`)
    in curve mode; None in plain mode (every client is admitted)."""
    if not security.curve:
        return None
    if not allowed_dir:
        raise keys.KeyFileError("%s: security.allowed_keys_dir is not set: point it at the allow-list folder "
                                "(with sensors/ and consumers/)" % what)
    folders = allowlist.role_folders(allowed_dir)
    return Authenticator(context, folders, allowlist.BACKEND_DOMAINS, what, log_interval_s, reload_s)
