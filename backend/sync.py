"""Frame sets by approximate capture time: per-sensor buffers, skew bound, late/duplicate/out-of-order frames.

Pure logic over an injected clock (`now_ns` arguments), so the live service, replay and tests behave the same
and deterministically. A frame set is emitted when every active sensor has a frame within `max_skew_ns` of the
newest pending capture time, or when the oldest pending frame has waited `max_wait_ns`. A sensor that sent
nothing for `sensor_timeout_ns` (counted from the first call for one never heard from) is no longer waited
for; its next message makes it active again.
"""
import bisect
from dataclasses import dataclass, field
from typing import Dict, Iterable, List, Optional, Tuple

from edgepose.proto.wire import Frame2D


@dataclass
class SensorSyncStats:
    """What happened to one sensor's messages (counters only grow; the service logs their deltas)."""

    received: int = 0
    used: int = 0
    left_out: int = 0        # older than the set's newest capture by more than max_skew: not in that set
    superseded: int = 0      # a newer frame of the same sensor went into the set instead
    late: int = 0            # not newer than the last emitted set: its set is gone (set times only increase)
    duplicate: int = 0       # same capture time as a frame already buffered or used
    out_of_order: int = 0    # older than this sensor's last used frame, or inserted before a buffered one
    future: int = 0          # stamped further ahead of the clock than future_tolerance_ns
    wrong_size: int = 0      # image size differs from the calibrated one (the sensor runs another resolution)
    timeouts: int = 0        # times the sensor went silent for longer than sensor_timeout_ns
    rejoins: int = 0         # times it came back after such a timeout
    skew_sum_ns: int = 0     # sum over used frames of (set reference time - capture time)
    skew_max_ns: int = 0

    @property
    def mean_skew_ms(self) -> float:
        """Mean lag of this sensor's used frames behind the newest capture of their sets."""
        return self.skew_sum_ns / self.used / 1e6 if self.used else 0.0


@dataclass
class FrameSet:
    """One frame per sensor that made it into the set, keyed by sensor id, and the set's reference time."""

    time_ns: int                     # newest capture time in the set
    frames: Dict[str, Frame2D]
    left_out: Tuple[str, ...] = ()   # active sensors that had no frame within max_skew of time_ns


@dataclass
class _Sensor:
    pending: List[Tuple[int, Frame2D]] = field(default_factory=list)   # sorted by capture_ns
    arrivals: List[int] = field(default_factory=list)                  # now_ns of each pending frame
    last_used_ns: Optional[int] = None
    last_seen_ns: Optional[int] = None
    active: bool = True
    stats: SensorSyncStats = field(default_factory=SensorSyncStats)


class FrameSync:
    """Group `Frame2D` messages of known sensors into frame sets by capture time.

    sensor_ids: the calibrated cameras; messages from any other id are counted in `unknown` and dropped.
    max_skew_ns: a frame older than the set's newest capture by more than this is left out (DESIGN.md: 67 ms).
    sensor_timeout_ns: silence after which a sensor is not waited for (config sync.sensor_timeout_s, 2 s).
    max_wait_ns: longest a pending frame waits for the other sensors before an incomplete set goes out;
      defaults to max_skew_ns (a frame that waited longer than the skew bound cannot gain a partner in time).
    future_tolerance_ns: frames stamped this far beyond the clock are dropped (a sensor with a broken clock
      would otherwise push every other sensor out of every set).
    max_pending: per-sensor buffer bound; the oldest pending frame is superseded beyond it.
    sizes: calibrated (width, height) per sensor; frames of another size are counted and dropped (their pixels
      do not fit the calibration).
    """

    def __init__(self, sensor_ids: Iterable[str], *, max_skew_ns: int = 67_000_000,
                 sensor_timeout_ns: int = 2_000_000_000, max_wait_ns: Optional[int] = None,
                 future_tolerance_ns: int = 1_000_000_000, max_pending: int = 8,
                 sizes: Optional[Dict[str, Tuple[int, int]]] = None):
        ids = list(sensor_ids)
        if not ids or len(set(ids)) != len(ids):
            raise ValueError(f"sensor ids {ids!r}: need at least one, each once "
                             "(check the calibration's camera names)")
        if max_skew_ns < 0 or sensor_timeout_ns <= 0 or max_pending < 1:
            raise ValueError(f"sync bounds must be positive: max_skew_ns={max_skew_ns} "
                             f"sensor_timeout_ns={sensor_timeout_ns} max_pending={max_pending}")
        self.max_skew_ns = int(max_skew_ns)
        self.sensor_timeout_ns = int(sensor_timeout_ns)
        self.max_wait_ns = int(max_skew_ns if max_wait_ns is None else max_wait_ns)
        self.future_tolerance_ns = int(future_tolerance_ns)
        self.max_pending = int(max_pending)
        self.sizes = {sid: tuple(size) for sid, size in (sizes or {}).items()}
        self._sensors = {sid: _Sensor() for sid in ids}
        self._last_set_ns: Optional[int] = None
        self.unknown: Dict[str, int] = {}
        self.sets = 0

    @property
    def sensor_ids(self) -> Tuple[str, ...]:
        return tuple(self._sensors)

    def stats(self) -> Dict[str, SensorSyncStats]:
        return {sid: s.stats for sid, s in self._sensors.items()}

    def active(self) -> Tuple[str, ...]:
        return tuple(sid for sid, s in self._sensors.items() if s.active)

    def push(self, frame: Frame2D, now_ns: int) -> bool:
        """Buffer one message; False (and counted) when it is dropped."""
        sensor = self._sensors.get(frame.sensor_id)
        if sensor is None:
            self.unknown[frame.sensor_id] = self.unknown.get(frame.sensor_id, 0) + 1
            return False
        self._expire(now_ns)
        st = sensor.stats
        if not sensor.active:
            sensor.active = True
            st.rejoins += 1 if st.received else 0
        st.received += 1
        sensor.last_seen_ns = now_ns
        size = self.sizes.get(frame.sensor_id)
        if size is not None and (frame.width, frame.height) != size:
            st.wrong_size += 1
            return False
        capture = int(frame.capture_ns)
        if capture > now_ns + self.future_tolerance_ns:
            st.future += 1
            return False
        captures = [c for c, _ in sensor.pending]
        if capture == sensor.last_used_ns or capture in captures:
            st.duplicate += 1
            return False
        if sensor.last_used_ns is not None and capture < sensor.last_used_ns:
            st.out_of_order += 1
            return False
        if self._last_set_ns is not None and capture <= self._last_set_ns:
            st.late += 1
            return False
        at = bisect.bisect(captures, capture)
        if at < len(captures):
            st.out_of_order += 1
        sensor.pending.insert(at, (capture, frame))
        sensor.arrivals.insert(at, now_ns)
        if len(sensor.pending) > self.max_pending:
            del sensor.pending[0], sensor.arrivals[0]
            st.superseded += 1
        return True

    def _expire(self, now_ns: int) -> None:
        for sensor in self._sensors.values():
            if sensor.last_seen_ns is None:
                sensor.last_seen_ns = now_ns
            elif sensor.active and now_ns - sensor.last_seen_ns > self.sensor_timeout_ns:
                sensor.active = False
                sensor.stats.timeouts += 1
                sensor.stats.superseded += len(sensor.pending)
                sensor.pending.clear()
                sensor.arrivals.clear()

    def pop(self, now_ns: int, *, flush: bool = False) -> Optional[FrameSet]:
        """The next frame set if one is ready at `now_ns` (or any pending one with `flush`), else None."""
        self._expire(now_ns)
        waiting = [s for s in self._sensors.values() if s.active and s.pending]
        if not waiting:
            return None
        ref = max(s.pending[-1][0] for s in waiting)
        lo = ref - self.max_skew_ns
        complete = all(s.pending and s.pending[-1][0] >= lo for s in self._sensors.values() if s.active)
        oldest_arrival = min(s.arrivals[0] for s in waiting)
        if not (complete or flush or now_ns - oldest_arrival >= self.max_wait_ns):
            return None
        frames, left_out = {}, []
        for sid, sensor in self._sensors.items():
            if not sensor.active:
                continue
            captures = [c for c, _ in sensor.pending]
            inside = bisect.bisect_left(captures, lo)
            if inside == len(captures):
                left_out.append(sid)
                sensor.stats.left_out += len(captures)
                del sensor.pending[:], sensor.arrivals[:]
                continue
            # The frame closest to ref is the newest one: all pending frames are <= ref by definition.
            capture, frame = sensor.pending[-1]
            st = sensor.stats
            st.used += 1
            st.superseded += len(captures) - inside - 1
            st.left_out += inside
            st.skew_sum_ns += ref - capture
            st.skew_max_ns = max(st.skew_max_ns, ref - capture)
            sensor.last_used_ns = capture
            del sensor.pending[:], sensor.arrivals[:]
            frames[sid] = frame
        self._last_set_ns = ref
        self.sets += 1
        return FrameSet(time_ns=ref, frames=frames, left_out=tuple(left_out))
