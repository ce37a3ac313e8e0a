"""Every frame to several backends: one `FrameSender` (its own PUSH socket, queue and self-healing link) per
endpoint.

A border camera of a zone split feeds both zones' backends. One PUSH socket connected to two endpoints would
deal the frames out in turn (ZeroMQ round-robins PUSH), not copy them; and one queue for both would let a dead
backend fill it for the live one. Here each endpoint has its own socket and `sndhwm` queue and each frame is
offered to each without blocking, so a backend that is down loses its own frames only.
"""
from typing import Dict, List, Optional, Sequence

import zmq
from edgepose.proto.security import SocketSecurity

from .sender import EndpointError, FrameSender


class FanOutSender:
    """`FrameSender`s to `endpoints` (distinct, at least one), each frame offered to every one.

    Counters as one FrameSender's: `sent` (frames at least one backend's socket took), `dropped` (refusals,
    summed over the endpoints: a frame one backend missed counts once for it); `senders` are the per-endpoint
    senders, `per_endpoint()` their counts and link states.
    """

    def __init__(self, endpoints: Sequence[str], sndhwm: int = 4, linger_ms: int = 200,
                 context: Optional[zmq.Context] = None, socket_security: Optional[SocketSecurity] = None,
                 server_key: Optional[bytes] = None):
        if not endpoints or len(set(endpoints)) < len(endpoints):
            raise EndpointError(f"sender.endpoints: {list(endpoints)}: expected distinct endpoints, at least one")
        self.senders: List[FrameSender] = []
        try:
            for endpoint in endpoints:
                self.senders.append(FrameSender(endpoint, sndhwm=sndhwm, linger_ms=linger_ms, context=context,
                                                socket_security=socket_security, server_key=server_key))
        except Exception:
            self.close()
            raise
        self.sent = 0

    @property
    def dropped(self) -> int:
        return sum(sender.dropped for sender in self.senders)

    def send(self, payload: bytes) -> bool:
        """Offer one message to every endpoint; True if at least one took it."""
        taken = [sender.send(payload) for sender in self.senders]
        if any(taken):
            self.sent += 1
            return True
        return False

    def flowing(self, within_s: float) -> bool:
        """`FrameSender.flowing` of any endpoint: False (the watchdog's cue to restart the sensor) only when
        every backend refused the frames for `within_s`; a restart while one takes them would cost that one its
        frames for the sake of another whose socket rebuilds itself anyway (`reconnect.HealingSocket`)."""
        return any(sender.flowing(within_s) for sender in self.senders)

    def per_endpoint(self) -> Dict[str, Dict[str, object]]:
        """By endpoint: frames its socket took and refused, its link's state (up, absent, ...) and rebuilds."""
        return {sender.endpoint: {"sent": sender.sent, "dropped": sender.dropped, "oversized": sender.oversized,
                                  "peer": sender.link.peer, "rebuilds": sender.link.rebuilds}
                for sender in self.senders}

    def close(self) -> None:
        """Close every socket, each waiting at most `linger_ms` for its queued frames."""
        for sender in self.senders:
            sender.close()
