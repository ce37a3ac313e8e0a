"""The backend's PUB sockets with subscriptions checked per subscriber: who may read which topic.

A PUB socket filters by topic but cannot tell subscribers apart, so any admitted client could read every
sensor's feedback. ZeroMQ's XPUB with `XPUB_MANUAL` hands each subscription to the application instead
of applying it: the subscription message carries its connection's ZAP metadata (User-Id, Role: see
`edgepose.auth.authenticator`), and a `setsockopt(SUBSCRIBE)` right after receiving it subscribes exactly
that connection. So a subscription the role may not have is never applied and the publisher never sends
that connection the topic (publisher-side filtering, no encryption per sensor needed). Consumers may
subscribe to anything; a sensor to its own feedback topic only.
"""
import logging
from typing import Callable, Optional

import zmq
from edgepose.proto.topics import feedback_topic

from .allowlist import CONSUMERS, SENSORS
from .authenticator import Authenticator, Identity

log = logging.getLogger(__name__)

# (role, identity, topic) -> whether that subscriber may read that topic
Policy = Callable[[str, str, bytes], bool]


def feedback_policy(role: str, name: str, topic: bytes) -> bool:
    """Consumers read every sensor's feedback; a sensor exactly its own topic (`feedback_topic(id)`)."""
    return role == CONSUMERS or (role == SENSORS and topic == feedback_topic(name))


def consumers_only(role: str, name: str, topic: bytes) -> bool:
    return role == CONSUMERS


class GuardedPublisher:
    """An XPUB (XPUB_MANUAL) that applies a subscription only when `policy` allows it to its sender; with no
    `auth` (plain mode) every subscription is applied. `drain()` takes the pending subscriptions: call it
    from the thread that publishes, often (each loop). Counters: `subscriptions` applied, `refused`."""

    def __init__(self, sock: zmq.Socket, auth: Optional[Authenticator], policy: Policy, what: str):
        self.socket, self.auth, self.policy, self.what = sock, auth, policy, what
        self.subscriptions = self.refused = 0

    def drain(self, max_messages: int = 1000) -> None:
        for _ in range(max_messages):
            try:
                frame = self.socket.recv(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return
            data = frame.bytes
            if not data or data[0] not in (0, 1):
                continue  # not a subscription (an XSUB peer's message): nothing to publish it to
            topic = data[1:]
            if data[0] == 0:
                self.socket.setsockopt(zmq.UNSUBSCRIBE, topic)
                continue
            who: Optional[Identity] = None if self.auth is None else self.auth.identify(frame)
            if self.auth is None or (who is not None and self.policy(who[0], who[1], topic)):
                self.socket.setsockopt(zmq.SUBSCRIBE, topic)
                self.subscriptions += 1
            else:
                self.refused += 1
                (log.warning if self.refused == 1 else log.debug)(
                    "%s: refused a subscription to %r by %s (%d refused so far): not that role's topic",
                    self.what, topic[:64], "a revoked key" if who is None else "%s %s" % who, self.refused)

    def send_multipart(self, parts: list) -> None:
        self.socket.send_multipart(parts)

    def close(self, linger: int = 0) -> None:
        self.socket.close(linger=linger)
