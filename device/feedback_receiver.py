"""The sensor's SUB socket for semantic feedback: its own topic only, the few newest messages only.

The backend publishes `[topic, payload]` per sensor. Each `poll()` drains whatever has arrived and keeps
the `keep` newest messages that decode; older ones are superseded and malformed ones are counted and
dropped. A few are kept, not one, because the backend aims each prediction at a frame still to come (its
horizon is the learnt pipeline delay): when the newest is for the next frame, the one before it is for
this frame, and `for_capture` picks it. The receive high-water mark is small so that a
sensor that falls behind drops old feedback inside ZeroMQ rather than buffering it, and MAXMSGSIZE stops
an oversized message before it is allocated. (ZMQ_CONFLATE would keep one message, but it does not
support multipart messages, so the draining is done here.)
"""
import logging
from collections import deque
from typing import Deque, Optional, Sequence

import zmq
from edgepose.proto import security, topics, wire

from .reconnect import HANDSHAKE_IVL_MS, HealingSocket
from .sender import EndpointError, connect_socket

log = logging.getLogger(__name__)


def feedback_for_capture(recent: Sequence[wire.Feedback2D], capture_ns: int,
                         max_ahead_ns: int = 0) -> wire.Feedback2D:
    """Of the feedback `recent` (oldest first, at least one), the one predicted for the latest target not
    after `capture_ns` + `max_ahead_ns` (the prediction for this frame), else the newest (which the pipeline
    then finds stale)."""
    usable = [f for f in recent if f.target_ns <= capture_ns + max_ahead_ns]
    return max(usable, key=lambda f: f.target_ns) if usable else recent[-1]


class FeedbackReceiver:
    """Subscribes to `topics.feedback_topic(sensor_id)` at `endpoint` (the backend binds PUB).

    `latest` is the newest valid Feedback2D so far (None before any), `recent` the `keep` newest, oldest
    first. Counters: `received` (valid messages decoded), `superseded` (drained unread because `keep`
    newer ones arrived), `malformed`. With `socket_security` (curve) it subscribes only to the backend
    holding `server_key`.
    """

    def __init__(self, endpoint: str, sensor_id: str, rcvhwm: int = 4,
                 max_message_bytes: int = topics.MAX_MESSAGE_BYTES, context: Optional[zmq.Context] = None,
                 socket_security: Optional[security.SocketSecurity] = None, server_key: Optional[bytes] = None,
                 keep: int = 4):
        if rcvhwm < 1:
            raise EndpointError(f"feedback rcvhwm: {rcvhwm} must be >= 1 (a small number such as 4)")
        if keep < 1:
            raise EndpointError(f"feedback keep: {keep} must be >= 1 (a small number such as 4)")
        self.endpoint = endpoint
        self.sensor_id = sensor_id
        self.topic = topics.feedback_topic(sensor_id)
        self.recent: Deque[wire.Feedback2D] = deque(maxlen=keep)
        self.received = 0
        self.superseded = 0
        self.malformed = 0
        options = {zmq.RCVHWM: rcvhwm, zmq.MAXMSGSIZE: max_message_bytes, zmq.LINGER: 0,
                   zmq.SUBSCRIBE: self.topic, zmq.HANDSHAKE_IVL: HANDSHAKE_IVL_MS}
        self.link = HealingSocket(lambda watch: connect_socket(context, zmq.SUB, endpoint, options,
                                                               "feedback.endpoint", "tcp://backend:5556",
                                                               socket_security, server_key, watch),
                                  "feedback from %s" % endpoint)

    @property
    def latest(self) -> Optional[wire.Feedback2D]:
        return self.recent[-1] if self.recent else None

    def poll(self) -> Optional[wire.Feedback2D]:
        """Drain pending messages without blocking; return the newest valid feedback received so far."""
        self.link.check()
        pending = []
        while True:
            try:
                pending.append(self.link.socket.recv_multipart(zmq.NOBLOCK))
            except zmq.Again:
                break
        fresh = []  # newest first; only as many decoded as can be kept
        position = len(pending)
        while position > 0 and len(fresh) < self.recent.maxlen:
            position -= 1
            feedback = self._decode(pending[position])
            if feedback is not None:
                fresh.append(feedback)
        self.received += len(fresh)
        self.superseded += position
        self.recent.extend(reversed(fresh))
        return self.latest

    def for_capture(self, capture_ns: int, max_ahead_ns: int = 0) -> Optional[wire.Feedback2D]:
        """Of the kept feedback, the one predicted for the latest target not after `capture_ns` +
        `max_ahead_ns` (the prediction for this frame), else the newest (the pipeline then finds it
        stale); None before any feedback."""
        return feedback_for_capture(self.recent, capture_ns, max_ahead_ns) if self.recent else None

    def _decode(self, parts) -> Optional[wire.Feedback2D]:
        """The Feedback2D in a `[topic, payload]` message, or None (counted, logged) when malformed."""
        if len(parts) != 2 or parts[0] != self.topic:
            reason = f"expected 2 parts [{self.topic!r}, payload], got {len(parts)} parts"
        else:
            try:
                feedback = wire.decode_feedback2d(parts[1])
            except wire.WireError as exc:
                reason = str(exc)
            else:
                if feedback.sensor_id == self.sensor_id:
                    return feedback
                reason = f"sensor_id {feedback.sensor_id!r} is not this sensor's {self.sensor_id!r}"
        self.malformed += 1
        # The first one is worth a warning; the rest show in the periodic stats (a flood must not flood logs).
        (log.warning if self.malformed == 1 else log.debug)("feedback message dropped (%d so far): %s",
                                                            self.malformed, reason)
        return None

    def close(self) -> None:
        self.link.close(0)
