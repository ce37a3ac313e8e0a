"""The backend's PULL socket for `Frame2D` messages: receive, decode and validate, count and drop bad ones."""
import logging
import time
from typing import TYPE_CHECKING, Callable, Dict, List, Optional

import zmq
from edgepose.proto import security
from edgepose.proto.topics import MAX_MESSAGE_BYTES
from edgepose.proto.wire import Frame2D, WireError, decode_frame2d_many

if TYPE_CHECKING:
    from edgepose.auth.authenticator import Authenticator

log = logging.getLogger(__name__)
MAX_WINDOW_IDS = 256   # sensor ids counted one by one in `Receiver.out_of_window`; the rest under "*"


def bind_socket(context: zmq.Context, kind: int, endpoint: str, what: str,
                options: Optional[Dict[int, int]] = None,
                socket_security: Optional[security.SocketSecurity] = None) -> zmq.Socket:
    """A socket of `kind` with `options` (and LINGER 0) bound to `endpoint`; a failure names the config key
    `endpoints.<what>`. With `socket_security` (curve) it is a CURVE server of ZAP domain `what`: only clients
    whose key the context's `edgepose.auth` Authenticator files under a role of that domain get in."""
    sock = context.socket(kind)
    sock.setsockopt(zmq.LINGER, 0)
    for option, value in (options or {}).items():
        sock.setsockopt(option, value)
    if socket_security is not None:
        security.secure_server(sock, socket_security, what)
    try:
        sock.bind(endpoint)
    except zmq.ZMQError as exc:
        sock.close()
        raise ValueError(f"endpoints.{what} {endpoint!r}: cannot bind ({exc}); pick a free address") from exc
    return sock


class Receiver:
    """Bind a PULL socket and hand out decoded frames.

    A message that does not decode (wrong bytes, several parts) is counted in `malformed` and dropped; the
    first reason of each `log_interval_s` is logged with how many followed it, so a misbehaving sender cannot
    flood the log. A message over MAX_MESSAGE_BYTES never arrives: zmq closes the connection that sent it.
    `socket_security`: as `bind_socket`. `tap(sensor_id, payload, received_ns)`, when set, sees every frame
    that decoded, as its bytes (the session recorder).

    A frame whose capture stamp lies more than `max_future_s` ahead of or `max_past_s` behind the backend's
    clock (`clock_ns`) is dropped and counted per sensor in `out_of_window[sensor_id]["future" | "past"]`
    (ids beyond the first MAX_WINDOW_IDS counted under "*"): a client with a skewed or hostile clock must not
    hold frame sets open or age the tracks. None: no bound on that side (offline tools, tests).

    With `auth` (curve) a frame is taken only from the sensor its key is filed as: a frame whose sensor_id is
    not its key's identity is dropped and counted in `spoofed[key identity]["claimed id"]`, one from a key
    removed from the allow-list since it connected in `revoked`.
    """

    def __init__(self, endpoint: str, *, context: Optional[zmq.Context] = None, rcvhwm: int = 1000,
                 log_interval_s: float = 5.0, clock: Callable[[], float] = time.monotonic,
                 socket_security: Optional[security.SocketSecurity] = None, max_future_s: Optional[float] = None,
                 max_past_s: Optional[float] = None, clock_ns: Callable[[], int] = time.time_ns,
                 auth: Optional["Authenticator"] = None):
        for key, value in (("max_future_s", max_future_s), ("max_past_s", max_past_s)):
            if value is not None and not value >= 0:
                raise ValueError(f"sync.{key}: {value!r} must be >= 0 seconds (such as 0.5 ahead, 30 behind)")
        self.socket = bind_socket(context or zmq.Context.instance(), zmq.PULL, endpoint, "frames",
                                  {zmq.MAXMSGSIZE: MAX_MESSAGE_BYTES, zmq.RCVHWM: rcvhwm}, socket_security)
        self.endpoint = self.socket.getsockopt_string(zmq.LAST_ENDPOINT)
        self.received = 0
        self.malformed = 0
        self._log_interval_s = log_interval_s
        self._clock = clock
        self._last_log = None
        self._unlogged = 0
        self.tap: Optional[Callable[[str, bytes, int], None]] = None
        self.max_future_ns = None if max_future_s is None else int(max_future_s * 1e9)
        self.max_past_ns = None if max_past_s is None else int(max_past_s * 1e9)
        self._clock_ns = clock_ns
        self.out_of_window: Dict[str, Dict[str, int]] = {}
        self.auth = auth
        self.spoofed: Dict[str, Dict[str, int]] = {}
        self.revoked = 0

    def _bad(self, reason: str, kind: str = "malformed") -> None:
        """Log a dropped frame at most once per interval; a malformed one is counted in `malformed`."""
        self.malformed += kind == "malformed"
        now = self._clock()
        if self._last_log is None or now - self._last_log >= self._log_interval_s:
            extra = f" (+{self._unlogged} more since the last report)" if self._unlogged else ""
            log.warning("dropped a %s Frame2D on %s: %s%s", kind, self.endpoint, reason, extra)
            self._last_log, self._unlogged = now, 0
        else:
            self._unlogged += 1

    def receive(self, timeout_ms: int, max_messages: int = 1000) -> List[Frame2D]:
        """Wait up to `timeout_ms` for a message, then drain what is queued (up to `max_messages`) and decode
        it in one batch (`decode_frame2d_many`: every sensor's frame at about the cost of one)."""
        if not self.socket.poll(timeout_ms, zmq.POLLIN):
            return []
        payloads, senders = [], []
        for _ in range(max_messages):
            try:
                parts = self.socket.recv_multipart(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                break
            self.received += 1
            if len(parts) != 1:
                self._bad(f"expected a single-part message, got {len(parts)} parts")
                continue
            if self.auth is not None:
                who = self.auth.identify(parts[0])
                if who is None:
                    self.revoked += 1
                    self._bad("its key was removed from the allow-list after it connected", "revoked")
                    continue
                senders.append(who[1])
            payloads.append(parts[0].bytes)
        return self.decode(payloads, senders if self.auth is not None else None)

    def decode(self, payloads: List[bytes], senders: Optional[List[str]] = None) -> List[Frame2D]:
        """The frames among `payloads`, in order; a malformed one is counted, logged (see above) and dropped.
        `senders`: the sensor id each payload's key is filed as (None: not checked)."""
        frames = []
        now_ns = self._clock_ns()
        for index, (payload, result) in enumerate(zip(payloads, decode_frame2d_many(payloads))):
            if isinstance(result, WireError):
                self._bad(str(result))
            elif senders is not None and result.sensor_id != senders[index]:
                self._spoofed(senders[index], result)
            elif not self._in_window(result, now_ns):
                continue
            else:
                frames.append(result)
                if self.tap is not None:
                    self.tap(result.sensor_id, payload, time.time_ns())
        return frames

    def _spoofed(self, key_id: str, frame: Frame2D) -> None:
        """Count and log a frame sent under another sensor's id (per key, the claimed ids bounded)."""
        claims = self.spoofed.setdefault(key_id, {})
        claimed = frame.sensor_id[:64] if frame.sensor_id in claims or len(claims) < MAX_WINDOW_IDS else "*"
        claims[claimed] = claims.get(claimed, 0) + 1
        self._bad(f"the key of sensor {key_id!r} sent a frame as sensor {frame.sensor_id[:64]!r}: a key speaks "
                  "only for the id its file is named after (allowed_keys_dir/sensors/ID.key)", "spoofed")

    def _in_window(self, frame: Frame2D, now_ns: int) -> bool:
        """Whether the frame's capture stamp is within the window around `now_ns`; else counted and logged."""
        ahead = frame.capture_ns - now_ns
        if self.max_future_ns is not None and ahead > self.max_future_ns:
            side, limit = "future", f"+{self.max_future_ns / 1e9:g} s (sync.max_future_s)"
        elif self.max_past_ns is not None and -ahead > self.max_past_ns:
            side, limit = "past", f"-{self.max_past_ns / 1e9:g} s (sync.max_past_s)"
        else:
            return True
        key = frame.sensor_id if frame.sensor_id in self.out_of_window or \
            len(self.out_of_window) < MAX_WINDOW_IDS else "*"
        counts = self.out_of_window.setdefault(key, {"future": 0, "past": 0})
        counts[side] += 1
        self._bad(f"sensor {frame.sensor_id[:64]!r} frame {frame.seq}: capture stamp {ahead / 1e9:+.3f} s from "
                  f"the backend's clock, beyond {limit}: is the sensor's clock synchronised (chrony)?", "mistimed")
        return False

    def close(self) -> None:
        self.socket.close(linger=0)
