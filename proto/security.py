"""ZeroMQ CURVE on every socket: one place that turns the `security` config section into socket options.

Servers (the backend's PULL/PUB sockets, the fleet's ROUTER) use `secure_server` and run one
`Authenticator` per zmq context: pyzmq's ZAP handler (`zmq.auth.thread.ThreadAuthenticator`) with an
allow-list folder of public key files, so only clients whose keys are there get in. Clients (the sensor's
PUSH, SUB and DEALER) use `secure_client` with the server's public key, so they talk only to that server.
`plain` mode (no CURVE) exists for a lab bench; it must be chosen explicitly in config and logs a warning
each time a process starts with it.
"""
import logging
import os
import threading
import time
from typing import Any, Dict, NamedTuple, Optional

import zmq

from . import keys

log = logging.getLogger(__name__)

CURVE = "curve"
PLAIN = "plain"
MODES = (CURVE, PLAIN)
KEYS_DIR = "/var/lib/edgepose/keys"   # where provisioning puts a board's keys (cli/provision.py)


class SocketSecurity(NamedTuple):
    """This process's identity on the wire: its CURVE keypair, or plain mode (no keys)."""

    mode: str
    public_key: Optional[bytes] = None
    secret_key: Optional[bytes] = None

    @property
    def curve(self) -> bool:
        return self.mode == CURVE


def load_security(mode: str, secret_key_path: Optional[str], what: str) -> SocketSecurity:
    """The keypair of `secret_key_path` (a 0600 NAME.key_secret file) in curve mode; nothing in plain mode.

    `what` names the process in messages ("sensor cam1", "backend", "fleet"). Raises KeyFileError (with the
    fix) for a missing, damaged or readable secret key and ValueError for an unknown mode.
    """
    if mode == PLAIN:
        log.warning("%s: security.mode is plain: sockets are NOT encrypted or authenticated; anyone on the "
                    "network can read, inject and reconfigure. Use it only on a lab bench.", what)
        return SocketSecurity(PLAIN)
    if mode != CURVE:
        raise ValueError("%s: security.mode %r: expected curve or plain" % (what, mode))
    if not secret_key_path:
        raise keys.KeyFileError("%s: security.secret_key is not set: point it at this machine's "
                                "NAME.key_secret (create one with `edgepose keys generate NAME`)" % what)
    public, secret = keys.load_secret_key(secret_key_path)
    return SocketSecurity(CURVE, public, secret)


def server_public_key(security: SocketSecurity, path: Optional[str], what: str) -> Optional[bytes]:
    """The public key of the server a client talks to (None in plain mode)."""
    if not security.curve:
        return None
    if not path:
        raise keys.KeyFileError("%s is not set: point it at the server's NAME.key file (from provisioning "
                                "or `edgepose keys generate`)" % what)
    return keys.load_public_key(path)


def secure_server(socket: zmq.Socket, security: SocketSecurity, domain: str = "*") -> None:
    """Make `socket` (before bind) a CURVE server; its clients are checked by the context's Authenticator
    against the allow-list of `domain`."""
    if security.curve:
        socket.setsockopt(zmq.CURVE_SECRETKEY, security.secret_key)
        socket.setsockopt(zmq.CURVE_PUBLICKEY, security.public_key)
        socket.setsockopt(zmq.CURVE_SERVER, 1)
        socket.setsockopt(zmq.ZAP_DOMAIN, domain.encode("ascii"))


def secure_client(socket: zmq.Socket, security: SocketSecurity, server_key: Optional[bytes]) -> None:
    """Make `socket` (before connect) a CURVE client that accepts only the server holding `server_key`."""
    if security.curve:
        if server_key is None:
            raise ValueError("a CURVE client needs the server's public key")
        socket.setsockopt(zmq.CURVE_SECRETKEY, security.secret_key)
        socket.setsockopt(zmq.CURVE_PUBLICKEY, security.public_key)
        socket.setsockopt(zmq.CURVE_SERVERKEY, server_key)


# The two kinds of refusal, each logged at most once per interval: (kind, message template).
KEY_REFUSED = "refused a client whose key is not in the allow-list: %s%s; add its NAME.key to the allow-list " \
              "folder if it belongs to the fleet"
HANDSHAKE_REFUSED = "refused a client that failed the CURVE handshake (no CURVE, or not this server's public " \
                    "key): %s%s"


class _DenialLog:
    """The authenticator's logger: refusals become one warning per interval and kind (with a count), the
    rest debug.

    pyzmq's ZAP handler logs every refused client at debug level as "DENIED ..."; a scanner or a
    misconfigured sensor retrying every 100 ms must not flood the journal, but must show.
    """

    def __init__(self, what: str, interval_s: float) -> None:
        self.what = what
        self.interval_s = interval_s
        self.denied = 0
        self._last = {}  # type: Dict[str, float]
        self._unlogged = {}  # type: Dict[str, int]

    def debug(self, message: str, *args: Any) -> None:
        text = message % args if args else message
        if text.startswith("DENIED"):
            self.refused(KEY_REFUSED, text)
        else:
            log.debug("%s", text)

    info = debug

    def warning(self, message: str, *args: Any) -> None:
        log.warning(message, *args)

    error = warning
    exception = warning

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


class Authenticator:
    """The ZAP handler of one zmq context: admits CURVE clients whose public key file is in the allow-list
    folder of the socket's domain (`allowed`: domain -> folder; one domain "*" for most processes).

    Started by `start_authenticator`; `denied` counts refused clients. `stop()` before the context is
    terminated.
    """

    def __init__(self, context: zmq.Context, allowed: Dict[str, str], what: str, log_interval_s: float = 5.0):
        from zmq.auth.thread import ThreadAuthenticator

        for folder in allowed.values():
            if not os.path.isdir(folder):
                raise keys.KeyFileError("%s: allow-list folder %s does not exist: create it and copy the "
                                        "clients' NAME.key files into it" % (what, folder))
        self.allowed = dict(allowed)
        self._log = _DenialLog(what, log_interval_s)
        self._auth = ThreadAuthenticator(context, log=self._log)
        self._auth.start()
        for domain, folder in self.allowed.items():
            self._auth.configure_curve(domain=domain, location=folder)
            count = len(self._auth.certs.get(domain, {}))
            (log.info if count else log.warning)("%s: %d allowed client key(s) in %s", what, count, folder)

    @property
    def denied(self) -> int:
        return self._log.denied

    def key_names(self, domain: str = "*") -> Dict[str, str]:
        """Allowed public key (Z85 text, as zmq's User-Id) -> its file name without suffix (a sensor id)."""
        import zmq.auth

        folder = self.allowed[domain]
        names = {}
        for entry in sorted(os.listdir(folder)):
            if entry.endswith(keys.PUBLIC_SUFFIX):
                try:
                    public = zmq.auth.load_certificate(os.path.join(folder, entry))[0]
                except (OSError, ValueError):
                    continue
                names[public.decode("ascii")] = entry[:-len(keys.PUBLIC_SUFFIX)]
        return names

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
        self._auth.stop()


def start_authenticator(context: zmq.Context, security: SocketSecurity, allowed_dir: Optional[str], what: str,
                        log_interval_s: float = 5.0) -> Optional[Authenticator]:
    """The context's Authenticator in curve mode (None in plain mode: every client is admitted)."""
    if not security.curve:
        return None
    if not allowed_dir:
        raise keys.KeyFileError("%s: security.allowed_keys_dir is not set: point it at a folder of the "
                                "clients' NAME.key files" % what)
    return Authenticator(context, {"*": allowed_dir}, what, log_interval_s)


def sensor_security(config: Dict[str, Any]) -> SocketSecurity:
    """The sensor's keypair from an effective sensor config (default path: KEYS_DIR/<sensor id>.key_secret)."""
    section = config["security"]
    sensor_id = config["sensor"]["id"]
    path = section["secret_key"] or os.path.join(KEYS_DIR, sensor_id + keys.SECRET_SUFFIX)
    return load_security(section["mode"], path, "sensor %s" % sensor_id)


def backend_security(config: Dict[str, Any], what: str = "backend") -> SocketSecurity:
    """The backend's keypair from an effective backend config."""
    section = config["security"]
    return load_security(section["mode"], section["secret_key"], what)
