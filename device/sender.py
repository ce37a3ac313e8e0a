"""The sensor's PUSH socket for Frame2D messages: never blocks, never queues without bound.

A frame is offered with `zmq.NOBLOCK`; when the high-water mark is reached, or no backend is connected,
ZeroMQ refuses it (`zmq.Again`) and the frame is counted as dropped: a stale skeleton is worth less than
the next one. `IMMEDIATE` keeps frames from queueing for a backend that is not (yet) connected, and a
bounded `LINGER` keeps shutdown from hanging on unsent frames. The socket rebuilds itself after a failed
handshake (`reconnect.HealingSocket`), so a sensor refused once comes back when the backend lets it in.
"""
import logging
import time
from typing import Callable, Dict, Optional

import zmq
from edgepose.proto.security import SocketSecurity, secure_client
from edgepose.proto.topics import MAX_PAYLOAD_BYTES

from .reconnect import ABSENT, HANDSHAKE_IVL_MS, HealingSocket

log = logging.getLogger(__name__)


class EndpointError(ValueError):
    """A socket option or endpoint from config that ZeroMQ cannot use; the message names it and the fix."""


def connect_socket(context: Optional[zmq.Context], kind: int, endpoint: str, options: Dict[int, object],
                   what: str, example: str, socket_security: Optional[SocketSecurity] = None,
                   server_key: Optional[bytes] = None,
                   before_connect: Optional[Callable[[zmq.Socket], None]] = None) -> zmq.Socket:
    """A socket of `kind` with `options` set, connected to `endpoint`; EndpointError names the config key
    `what` and an `example` endpoint when ZeroMQ refuses the endpoint. With `socket_security` (curve) the
    socket is a CURVE client that talks only to the server holding `server_key`. `before_connect(socket)`
    runs just before connecting (a monitor that must see the first handshake)."""
    socket = (context or zmq.Context.instance()).socket(kind)
    for option, value in options.items():
        socket.setsockopt(option, value)
    if socket_security is not None:
        secure_client(socket, socket_security, server_key)
    if before_connect is not None:
        before_connect(socket)
    try:
        socket.connect(endpoint)
    except zmq.ZMQError as exc:
        socket.close(0)
        raise EndpointError(f"{what}: cannot connect to {endpoint!r} ({exc}); use a ZeroMQ endpoint such as "
                            f"{example}") from exc
    return socket


class FrameSender:
    """Connects a PUSH socket to `endpoint` (the backend binds PULL) and sends single-part messages.

    `sndhwm` is the most frames ZeroMQ holds for the backend (keep it small: the sensor wants the newest
    frame delivered, not a backlog); `linger_ms` bounds how long `close()` waits for them.
    Counters: `sent` (accepted by ZeroMQ), `dropped` (refused: queue full or no backend), `oversized`
    (larger than `topics.MAX_PAYLOAD_BYTES`, which the backend would drop unseen under CURVE; also counted in
    `dropped`). With
    `socket_security` (curve) it is a CURVE client that talks only to the backend holding `server_key`.
    `link` is the self-healing socket (its `peer`, `refusals`, `rebuilds`).
    """

    def __init__(self, endpoint: str, sndhwm: int = 4, linger_ms: int = 200,
                 context: Optional[zmq.Context] = None, socket_security: Optional[SocketSecurity] = None,
                 server_key: Optional[bytes] = None):
        if sndhwm < 1:
            raise EndpointError(f"sender.sndhwm: {sndhwm} must be >= 1 (a small number such as 4)")
        if linger_ms < 0:
            raise EndpointError(f"sender.linger_ms: {linger_ms} must be >= 0 (-1 would wait forever)")
        self.endpoint = endpoint
        self.sent = 0
        self.dropped = 0
        self.oversized = 0
        self._failing_since = None  # type: Optional[float]  # first refused offer since the last one taken
        options = {zmq.SNDHWM: sndhwm, zmq.LINGER: linger_ms, zmq.IMMEDIATE: 1, zmq.HANDSHAKE_IVL: HANDSHAKE_IVL_MS}
        self.link = HealingSocket(lambda watch: connect_socket(context, zmq.PUSH, endpoint, options, "sender.endpoint",
                                                               "tcp://backend:5555", socket_security, server_key,
                                                               watch), "sender to %s" % endpoint)

    def send(self, payload: bytes) -> bool:
        """Offer one message; True if ZeroMQ took it, False (and counted) if it was dropped."""
        self.link.check()
        if len(payload) > MAX_PAYLOAD_BYTES:
            self.oversized += 1
            self.dropped += 1
            (log.warning if self.oversized == 1 else log.debug)(
                "frame of %d bytes not sent: larger than the %d the backend takes (%d so far)", len(payload),
                MAX_PAYLOAD_BYTES, self.oversized)
            return False
        try:
            self.link.socket.send(payload, zmq.NOBLOCK, copy=False)
        except zmq.Again:
            self.dropped += 1
            if self._failing_since is None:
                self._failing_since = time.monotonic()
            return False
        self.sent += 1
        self._failing_since = None
        return True

    def flowing(self, within_s: float) -> bool:
        """False when frames offered for `within_s` were all refused while something answers on the backend's
        port (a refused key, a foreign service, a backend that takes nothing); True while they are taken, while
        none are offered (a lost camera is the source's to reopen) or while nothing listens there (the
        backend is down: restarting the sensor would not help). The watchdog's honest signal."""
        failing = self._failing_since is not None and time.monotonic() - self._failing_since >= within_s
        return not failing or self.link.peer == ABSENT

    def close(self) -> None:
        """Close the socket, waiting at most `linger_ms` for frames still queued."""
        self.link.close()
