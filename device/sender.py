"""The sensor's PUSH socket for Frame2D messages: never blocks, never queues without bound.

A frame is offered with `zmq.NOBLOCK`; when the high-water mark is reached, or no backend is connected,
ZeroMQ refuses it (`zmq.Again`) and the frame is counted as dropped: a stale skeleton is worth less than
the next one. `IMMEDIATE` keeps frames from queueing for a backend that is not (yet) connected, and a
bounded `LINGER` keeps shutdown from hanging on unsent frames.
"""
import logging
from typing import Optional

import zmq

log = logging.getLogger(__name__)


class EndpointError(ValueError):
    """A socket option or endpoint from config that ZeroMQ cannot use; the message names it and the fix."""


class FrameSender:
    """Connects a PUSH socket to `endpoint` (the backend binds PULL) and sends single-part messages.

    `sndhwm` is the most frames ZeroMQ holds for the backend (keep it small: the sensor wants the newest
    frame delivered, not a backlog); `linger_ms` bounds how long `close()` waits for them.
    Counters: `sent` (accepted by ZeroMQ), `dropped` (refused: queue full or no backend).
    """

    def __init__(self, endpoint: str, sndhwm: int = 4, linger_ms: int = 200,
                 context: Optional[zmq.Context] = None):
        if sndhwm < 1:
            raise EndpointError(f"sender.sndhwm: {sndhwm} must be >= 1 (a small number such as 4)")
        if linger_ms < 0:
            raise EndpointError(f"sender.linger_ms: {linger_ms} must be >= 0 (-1 would wait forever)")
        self.endpoint = endpoint
        self.sent = 0
        self.dropped = 0
        self._socket = (context or zmq.Context.instance()).socket(zmq.PUSH)
        self._socket.setsockopt(zmq.SNDHWM, sndhwm)
        self._socket.setsockopt(zmq.LINGER, linger_ms)
        self._socket.setsockopt(zmq.IMMEDIATE, 1)
        try:
            self._socket.connect(endpoint)
        except zmq.ZMQError as exc:
            self._socket.close(0)
            raise EndpointError(f"sender.endpoint: cannot connect to {endpoint!r} ({exc}); "
                             "use a ZeroMQ endpoint such as tcp://backend:5555") from exc

    def send(self, payload: bytes) -> bool:
        """Offer one message; True if ZeroMQ took it, False (and counted) if it was dropped."""
        try:
            self._socket.send(payload, zmq.NOBLOCK, copy=False)
        except zmq.Again:
            self.dropped += 1
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        """Close the socket, waiting at most `linger_ms` for frames still queued."""
        self._socket.close()
