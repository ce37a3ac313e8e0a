"""The sensor's SUB socket for semantic feedback: its own topic only, newest message only.

The backend publishes `[topic, payload]` per sensor. Each `poll()` drains whatever has arrived and keeps
the newest message that decodes; older ones are superseded (a prediction is only worth its latest
version) and malformed ones are counted and dropped. The receive high-water mark is small so that a
sensor that falls behind drops old feedback inside ZeroMQ rather than buffering it, and MAXMSGSIZE stops
an oversized message before it is allocated. (ZMQ_CONFLATE would keep one message, but it does not
support multipart messages, so the draining is done here.)
"""
import logging
from typing import Optional

import zmq
from edgepose.proto import security, topics, wire

from .sender import EndpointError, connect_socket

log = logging.getLogger(__name__)


class FeedbackReceiver:
    """Subscribes to `topics.feedback_topic(sensor_id)` at `endpoint` (the backend binds PUB).

    `latest` is the newest valid Feedback2D so far (None before any). Counters: `received` (valid
    messages decoded), `superseded` (drained unread because a newer one arrived), `malformed`. With
    `socket_security` (curve) it subscribes only to the backend holding `server_key`.
    """

    def __init__(self, endpoint: str, sensor_id: str, rcvhwm: int = 4,
                 max_message_bytes: int = topics.MAX_MESSAGE_BYTES, context: Optional[zmq.Context] = None,
                 socket_security: Optional[security.SocketSecurity] = None, server_key: Optional[bytes] = None):
        if rcvhwm < 1:
            raise EndpointError(f"feedback rcvhwm: {rcvhwm} must be >= 1 (a small number such as 4)")
        self.endpoint = endpoint
        self.sensor_id = sensor_id
        self.topic = topics.feedback_topic(sensor_id)
        self.latest = None  # type: Optional[wire.Feedback2D]
        self.received = 0
        self.superseded = 0
        self.malformed = 0
        options = {zmq.RCVHWM: rcvhwm, zmq.MAXMSGSIZE: max_message_bytes, zmq.LINGER: 0,
                   zmq.SUBSCRIBE: self.topic}
        self._socket = connect_socket(context, zmq.SUB, endpoint, options, "feedback.endpoint",
                                      "tcp://backend:5556", socket_security, server_key)

    def poll(self) -> Optional[wire.Feedback2D]:
        """Drain pending messages without blocking; return the newest valid feedback received so far."""
        pending = []
        while True:
            try:
                pending.append(self._socket.recv_multipart(zmq.NOBLOCK))
            except zmq.Again:
                break
        for position in range(len(pending) - 1, -1, -1):
            feedback = self._decode(pending[position])
            if feedback is not None:
                self.latest = feedback
                self.received += 1
                self.superseded += position
                break
        return self.latest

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
        self._socket.close(0)
