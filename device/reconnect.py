"""A connecting ZeroMQ socket that recreates itself when its peer refuses it or does not speak ZeroMQ.

libzmq reconnects by itself after a lost TCP connection, but not after a failed handshake: a CURVE server
that refuses the key (ZAP 400), a plain-mode peer, or a foreign service on the port (libzmq then reports
only a disconnect) end the session for good, and the socket never connects again. `HealingSocket` watches
the socket's monitor events and, after a handshake failure or a disconnect, closes the socket and builds a
new one with `make()` after a bounded, jittered back-off (reset by the next successful handshake); a
rebuild after an ordinary disconnect only does what libzmq would have done. `check()` does it in the
owner's thread (ZeroMQ sockets belong to one thread): call it before each use. A short handshake timeout
(`HANDSHAKE_IVL`) makes a silent foreign service fail fast instead of holding the connection for 30 s.

libzmq below 4.3 (pyzmq 17 on old boards may be built against one) has no handshake events; there a
connection counts as up once TCP connects, and the rest works the same.
"""
import itertools
import logging
import random
import time
from typing import Callable, Optional

import zmq
from zmq.utils.monitor import parse_monitor_message

log = logging.getLogger(__name__)


def _event(name: str, value: int) -> int:
    """A monitor event number: pyzmq's name where it has one, else libzmq's stable value from zmq.h."""
    return getattr(zmq, name, value)


HANDSHAKE_SUCCEEDED = _event("EVENT_HANDSHAKE_SUCCEEDED", 0x1000)
HANDSHAKE_FAILED = (_event("EVENT_HANDSHAKE_FAILED_NO_DETAIL", 0x0800) | _event("EVENT_HANDSHAKE_FAILED_PROTOCOL", 0x2000)
                    | _event("EVENT_HANDSHAKE_FAILED_AUTH", 0x4000))
HAS_HANDSHAKE_EVENTS = zmq.zmq_version_info() >= (4, 3)
WATCHED = (zmq.EVENT_CONNECTED | zmq.EVENT_CONNECT_RETRIED | zmq.EVENT_DISCONNECTED | HANDSHAKE_SUCCEEDED
           | HANDSHAKE_FAILED)

# A handshake that has not finished after this long fails (libzmq's default is 30 s): a silent foreign
# service on the port then costs 2 s, not 30.
HANDSHAKE_IVL_MS = 2000

# Each monitor gets its own inproc address: pyzmq's default is named after the socket's file descriptor,
# which a rebuilt socket may reuse while the old monitor's endpoint is still being torn down.
_MONITOR_NUMBERS = itertools.count()

# Peer states as the monitor shows them.
CONNECTING, UP, ABSENT, REFUSED = "connecting", "up", "absent", "refused"


class Backoff:
    """Delays before recreating a socket: `first_s`, doubling up to `max_s`, each scaled by a random factor
    in [1 - jitter, 1] so that many sensors refused together do not retry in step."""

    def __init__(self, first_s: float = 0.2, max_s: float = 2.0, jitter: float = 0.5,
                 rng: Optional[random.Random] = None):
        if not 0 < first_s <= max_s:
            raise ValueError("back-off: need 0 < first_s <= max_s, got first_s=%r max_s=%r" % (first_s, max_s))
        if not 0 <= jitter < 1:
            raise ValueError("back-off: jitter %r must be in [0, 1)" % (jitter,))
        self.first_s, self.max_s, self.jitter = first_s, max_s, jitter
        self._rng = rng or random.Random()
        self._next = first_s

    def delay(self) -> float:
        """The next delay (then doubles the base, up to `max_s`)."""
        base, self._next = self._next, min(self._next * 2, self.max_s)
        return base * (1 - self.jitter * self._rng.random())

    def reset(self) -> None:
        self._next = self.first_s


class HealingSocket:
    """The socket `make(watch)` builds (created, options set, `watch(socket)` called, then connected: so
    that the monitor sees the first handshake too), rebuilt after handshake failures.

    `socket` is the current one (it changes when rebuilt: do not keep it). `peer` is what the monitor last
    said: CONNECTING, UP (handshake done), ABSENT (nothing listens: the peer is down) or REFUSED (the peer
    answered but the handshake failed). Counters: `refusals` (failed handshakes), `rebuilds`.
    """

    def __init__(self, make: Callable[[Callable[[zmq.Socket], None]], zmq.Socket], what: str, backoff: Optional[Backoff] = None,
                 clock: Callable[[], float] = time.monotonic):
        self.what = what
        self.peer = CONNECTING
        self.refusals = 0
        self.rebuilds = 0
        self._make, self._clock = make, clock
        self._backoff = backoff or Backoff()
        self._rebuild_at = None  # type: Optional[float]
        self._monitor = None  # type: Optional[zmq.Socket]
        self.socket = self._build()

    def check(self) -> bool:
        """Read pending monitor events; rebuild the socket when one is due. True when it was rebuilt."""
        while self._monitor.poll(0):
            self._on_event(parse_monitor_message(self._monitor.recv_multipart())["event"])
        if self._rebuild_at is None or self._clock() < self._rebuild_at:
            return False
        self._rebuild_at = None
        self._close()
        self.socket = self._build()
        self.peer = CONNECTING
        self.rebuilds += 1
        return True

    def _build(self) -> zmq.Socket:
        """A new socket from `make`; when it raises (an endpoint ZeroMQ refuses), its monitor is closed too."""
        try:
            return self._make(self._watch)
        except Exception:
            if self._monitor is not None:
                self._monitor.close(0)
            raise

    def _watch(self, sock: zmq.Socket) -> None:
        self._monitor = sock.get_monitor_socket(WATCHED, "inproc://edgepose-link-monitor-%d" % next(_MONITOR_NUMBERS))

    def _on_event(self, event: int) -> None:
        if event & HANDSHAKE_FAILED:
            self.refusals += 1
            self.peer = REFUSED
            self._schedule("the handshake failed (key not allowed, no CURVE, or not a ZeroMQ service)")
        elif event == HANDSHAKE_SUCCEEDED or (event == zmq.EVENT_CONNECTED and not HAS_HANDSHAKE_EVENTS):
            self.peer = UP
            self._backoff.reset()
        elif event == zmq.EVENT_CONNECT_RETRIED:
            self.peer = ABSENT
        elif event == zmq.EVENT_DISCONNECTED:
            if self.peer in (CONNECTING, ABSENT):  # dropped before the handshake finished: not ZeroMQ
                self.refusals += 1
            self.peer = CONNECTING
            self._schedule("the connection dropped")

    def _schedule(self, reason: str) -> None:
        if self._rebuild_at is not None:
            return
        delay = self._backoff.delay()
        self._rebuild_at = self._clock() + delay
        (log.warning if self.refusals <= 1 else log.debug)(
            "%s: %s; reconnecting with a new socket in %.2f s (%d refusal(s) so far)", self.what, reason, delay,
            self.refusals)

    def _close(self) -> None:
        self.socket.disable_monitor()
        self._monitor.close(0)
        self.socket.close(0)

    def close(self, linger: Optional[int] = None) -> None:
        """Close the socket (waiting up to `linger` ms, default the socket's LINGER, for queued messages)."""
        self.socket.disable_monitor()
        self._monitor.close(0)
        self.socket.close(linger)
