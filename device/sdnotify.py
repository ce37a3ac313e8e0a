"""A tiny sd_notify(3) client: readiness, status and watchdog pings to systemd.

systemd's protocol is one datagram of newline-separated ``KEY=value`` lines to the Unix socket named by
``$NOTIFY_SOCKET`` (a leading ``@`` means the Linux abstract namespace). Hand-written because the only
libraries for it (python-systemd, sdnotify) are an extra dependency on the board for twenty lines of code.
Without ``$NOTIFY_SOCKET`` (not under systemd, or ``Type=simple``) every call is a no-op that returns False.
"""

import logging
import os
import socket
import threading
from typing import Callable, Mapping, Optional

log = logging.getLogger(__name__)

HealthCheck = Callable[[], bool]


def _socket_address(value: str) -> str:
    """The address to ``sendto``: ``@name`` becomes the abstract-namespace name ``\\0name``."""
    if value.startswith("@"):
        return "\0" + value[1:]
    return value


class Notifier:
    """Sends sd_notify datagrams to the socket systemd named in the environment.

    ``environ`` defaults to ``os.environ``; pass a mapping to aim at another socket (tests, nested runs).
    """

    def __init__(self, environ: Optional[Mapping[str, str]] = None) -> None:
        env = os.environ if environ is None else environ
        value = env.get("NOTIFY_SOCKET", "")
        self.address = _socket_address(value) if value else None
        self._sock: Optional[socket.socket] = None
        self._lock = threading.Lock()

    @property
    def enabled(self) -> bool:
        """True when there is a notify socket to talk to."""
        return self.address is not None

    def notify(self, message: str) -> bool:
        """Send one datagram (e.g. ``"READY=1\\nSTATUS=ok"``); False when disabled or the send failed."""
        if self.address is None:
            return False
        data = message.encode("utf-8")
        with self._lock:
            try:
                if self._sock is None:
                    self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.sendto(data, self.address)
            except OSError as exc:
                log.warning("sd_notify to %r failed: %s (is systemd's NOTIFY_SOCKET still there?)",
                            self.address, exc)
                return False
        return True

    def ready(self, status: Optional[str] = None) -> bool:
        """Tell systemd start-up is done (``Type=notify`` units are 'active' from now)."""
        return self.notify("READY=1" if status is None else "READY=1\nSTATUS=" + _one_line(status))

    def status(self, text: str) -> bool:
        """Set the free-form status line that ``systemctl status`` shows."""
        return self.notify("STATUS=" + _one_line(text))

    def watchdog(self) -> bool:
        """Reset the service watchdog timer (``WatchdogSec=``)."""
        return self.notify("WATCHDOG=1")

    def stopping(self) -> bool:
        """Tell systemd the service is shutting down on its own."""
        return self.notify("STOPPING=1")

    def close(self) -> None:
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None


def _one_line(text: str) -> str:
    """A status must not contain a newline: it would start a new KEY=value assignment."""
    return " ".join(str(text).split())


def watchdog_interval_s(environ: Optional[Mapping[str, str]] = None) -> Optional[float]:
    """Half of ``$WATCHDOG_USEC`` in seconds (sd_watchdog_enabled's advice), or None when no watchdog.

    ``$WATCHDOG_PID``, when set, must be this process: otherwise the watchdog is meant for another one.
    """
    env = os.environ if environ is None else environ
    usec = env.get("WATCHDOG_USEC", "")
    if not usec:
        return None
    pid = env.get("WATCHDOG_PID", "")
    if pid and pid != str(os.getpid()):
        return None
    try:
        value = int(usec)
    except ValueError:
        log.warning("ignoring WATCHDOG_USEC=%r: not an integer number of microseconds", usec)
        return None
    if value <= 0:
        return None
    return value / 2e6


class WatchdogPinger:
    """A daemon thread that sends ``WATCHDOG=1`` every ``interval_s`` while ``healthy()`` returns True.

    ``healthy`` answers whether capture, inference and sending all made progress recently; when it says
    False (or raises) the ping is skipped, so a stalled pipeline lets systemd's watchdog fire and restart
    the service. ``interval_s`` defaults to half of ``$WATCHDOG_USEC``; with no watchdog ``start()`` does
    nothing.
    """

    def __init__(self, notifier: Notifier, healthy: HealthCheck, interval_s: Optional[float] = None) -> None:
        if interval_s is None:
            interval_s = watchdog_interval_s()
        if interval_s is not None and interval_s <= 0:
            raise ValueError(f"watchdog interval_s must be > 0 seconds, got {interval_s!r}")
        self.notifier = notifier
        self.healthy = healthy
        self.interval_s = interval_s
        self.pings = 0
        self.skipped = 0
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None

    def _is_healthy(self) -> bool:
        try:
            return bool(self.healthy())
        except Exception:  # a broken health check must read as unhealthy, never kill the pinger
            log.exception("watchdog health check raised; not pinging")
            return False

    def tick(self) -> bool:
        """One round: ping if healthy. Returns whether a ping was sent."""
        if self._is_healthy() and self.notifier.watchdog():
            self.pings += 1
            return True
        self.skipped += 1
        return False

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            if not self.tick():
                log.warning("pipeline not healthy: watchdog ping skipped (%d so far)", self.skipped)

    def start(self) -> "WatchdogPinger":
        if self.interval_s is None or not self.notifier.enabled or self._thread is not None:
            return self
        self._thread = threading.Thread(target=self._run, name="sd-watchdog", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def __enter__(self) -> "WatchdogPinger":
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()
