"""The ZAP handler of the servers (backend, fleet): CURVE clients admitted by allow-list folders of public
key files, refusals logged once per interval, failed handshakes watched on the bound sockets.

Moved out of the wire contract (`edgepose.proto.security` keeps what both sides need to secure a socket);
the sensor never runs this.
"""
import logging
import os
import threading
import time
from typing import Any, Dict, Optional

import zmq
from edgepose.proto import keys
from edgepose.proto.security import SocketSecurity

log = logging.getLogger(__name__)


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
