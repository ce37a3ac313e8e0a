"""Frame sets by approximate capture time: per-sensor queues, the closest captures, late/duplicate/out-of-order frames.

Pure logic over an injected clock (`now_ns` arguments), so the live service, replay and tests behave the same
and deterministically. As ROS message_filters' ApproximateTime: the pivot is the latest of the sensors' oldest
pending captures (no set can be earlier without leaving that sensor out); every other sensor contributes the
frame that, with the pivot, minimises the spread of the set's capture times (frames farther than `max_skew_ns`
from the pivot are left out). The set goes out when no later frame can improve it, or when the pivot frame has
waited `max_wait_ns`, with the sensors present. No later frame of a sensor can improve the set when it has a
pending frame at or after the pivot (its later arrivals are later captures, farther from the pivot) or when
its next capture, at least its shortest recent frame interval after its newest (ROS's inter-message lower
bound, learnt from the stream), could not give a set of more sensors or less spread: so a set of sensors at
one frame rate goes out when its last frame arrives, not a frame period later. A sensor that sent
nothing for `sensor_timeout_ns` (counted from the first call for one never heard from) is no longer waited
for; its next message makes it active again.
"""
import bisect
import logging
from collections import deque
from dataclasses import dataclass, field
from typing import Deque, Dict, Iterable, List, Optional, Set, Tuple

from edgepose.proto.wire import Frame2D

LOG = logging.getLogger(__name__)
_SIZES_WARNED = 3   # wrong image sizes warned of per sensor

_INTERVALS = 8   # recent capture intervals per sensor whose minimum bounds the next capture
_OFFSET_WINDOW = 64   # recent arrivals per sensor whose smallest lag is its clock offset estimate


@dataclass
class SensorSyncStats:
    """What happened to one sensor's messages (counters only grow; the service logs their deltas)."""

    received: int = 0
    used: int = 0
    left_out: int = 0        # farther than max_skew from a set's pivot and never to be used: dropped
    superseded: int = 0      # a frame of the same sensor closer to the pivot went into the set instead: dropped
    late: int = 0            # not newer than the last emitted set's pivot: its set is gone (pivots only increase)
    duplicate: int = 0       # same capture time as a frame already buffered or used
    out_of_order: int = 0    # older than this sensor's last used frame, or inserted before a buffered one
    future: int = 0          # stamped further ahead of the clock than future_tolerance_ns
    wrong_size: int = 0      # image size differs from the calibrated one (the sensor runs another resolution)
    timeouts: int = 0        # times the sensor went silent for longer than sensor_timeout_ns
    rejoins: int = 0         # times it came back after such a timeout
    skew_sum_ns: int = 0     # sum over used frames of |capture time - set pivot|
    skew_max_ns: int = 0
    lags_ns: Deque[int] = field(default_factory=lambda: deque(maxlen=_OFFSET_WINDOW), repr=False)

    def arrived(self, frame: Frame2D, now_ns: int) -> None:
        """Note one message's lag: arrival on the backend's clock minus its send time on the sensor's."""
        self.lags_ns.append(now_ns - int(frame.send_ns))

    @property
    def clock_offset_ms(self) -> Optional[float]:
        """The backend's clock minus the sensor's, estimated as the smallest lag over the last
        `_OFFSET_WINDOW` messages (so it includes the shortest network transit, well under 1 ms on a LAN):
        tens of ms or more mean the sensor's clock is off and its frames will miss their sets. None before
        the first message."""
        return min(self.lags_ns) / 1e6 if self.lags_ns else None

    @property
    def dropped(self) -> int:
        """Frames buffered but never used in a set (left out, superseded, or lost at a timeout)."""
        return self.left_out + self.superseded

    @property
    def mean_skew_ms(self) -> float:
        """Mean distance of this sensor's used frames from the pivots of their sets."""
        return self.skew_sum_ns / self.used / 1e6 if self.used else 0.0


@dataclass
class FrameSet:
    """One frame per sensor that made it into the set, keyed by sensor id, and the set's reference time."""

    time_ns: int                     # the pivot: every frame of the set is within max_skew of it
    frames: Dict[str, Frame2D]
    left_out: Tuple[str, ...] = ()   # active sensors that had no frame within max_skew of time_ns


@dataclass
class _Sensor:
    captures: List[int] = field(default_factory=list)       # pending capture_ns, ascending
    frames: List[Frame2D] = field(default_factory=list)     # the pending frames, in that order
    arrivals: List[int] = field(default_factory=list)       # now_ns of each pending frame
    last_used_ns: Optional[int] = None
    newest_ns: Optional[int] = None                          # newest capture buffered so far
    previous_ns: Optional[int] = None                        # the last capture that left the queue (used or not)
    intervals: Deque[int] = field(default_factory=lambda: deque(maxlen=_INTERVALS))   # between in-order captures
    last_seen_ns: Optional[int] = None
    active: bool = True
    stats: SensorSyncStats = field(default_factory=SensorSyncStats)

    def discard(self, count: int) -> None:
        """Forget the `count` oldest pending frames."""
        if count:
            self.previous_ns = self.captures[count - 1]
        del self.captures[:count], self.frames[:count], self.arrivals[:count]

    def skipped(self) -> bool:
        """Whether its oldest pending frame comes after a gap in its stream (a capture it skipped): at least 1.5
        of its shortest recent frame interval after the frame before it."""
        return (self.previous_ns is not None and bool(self.intervals)
                and 2 * (self.captures[0] - self.previous_ns) >= 3 * min(self.intervals))

    def next_capture(self) -> Optional[int]:
        """The earliest capture time its next frame can have (after its newest, by its shortest recent frame
        interval), or None while no interval is known."""
        return self.newest_ns + min(self.intervals) if self.intervals else None


class FrameSync:
    """Group `Frame2D` messages of known sensors into frame sets of the closest capture times.

    sensor_ids: the calibrated cameras; messages from any other id are counted in `unknown` and dropped.
    max_skew_ns: a frame farther than this from the set's pivot is left out (config sync.max_skew_s, 67 ms: two frames at 30 Hz).
    sensor_timeout_ns: silence after which a sensor is not waited for (config sync.sensor_timeout_s, 2 s).
    max_wait_ns: longest the pivot frame waits for closer partners before the set goes out with the sensors
      present (config sync.max_wait_s); it must cover the spread of the sensors' latencies.
    future_tolerance_ns: frames stamped this far beyond the clock are dropped (a sensor with a broken clock
      would otherwise push every other sensor out of every set).
    max_pending: per-sensor buffer bound; the oldest pending frame is superseded beyond it.
    sizes: calibrated (width, height) per sensor; frames of another size are counted and dropped (their pixels
      do not fit the calibration).
    """

    def __init__(self, sensor_ids: Iterable[str], *, max_skew_ns: int = 67_000_000,
                 sensor_timeout_ns: int = 2_000_000_000, max_wait_ns: int = 100_000_000,
                 future_tolerance_ns: int = 1_000_000_000, max_pending: int = 8,
                 sizes: Optional[Dict[str, Tuple[int, int]]] = None):
        ids = list(sensor_ids)
        if not ids or len(set(ids)) != len(ids):
            raise ValueError(f"sensor ids {ids!r}: need at least one, each once "
                             "(check the calibration's camera names)")
        if max_skew_ns < 0 or max_wait_ns < 0 or sensor_timeout_ns <= 0 or max_pending < 1:
            raise ValueError(f"sync bounds must be positive: max_skew_ns={max_skew_ns} max_wait_ns={max_wait_ns} "
                             f"sensor_timeout_ns={sensor_timeout_ns} max_pending={max_pending}")
        self.max_skew_ns = int(max_skew_ns)
        self.sensor_timeout_ns = int(sensor_timeout_ns)
        self.max_wait_ns = int(max_wait_ns)
        self.future_tolerance_ns = int(future_tolerance_ns)
        self.max_pending = int(max_pending)
        self.sizes = {sid: tuple(size) for sid, size in (sizes or {}).items()}
        self._sensors = {sid: _Sensor() for sid in ids}
        self._last_set_ns: Optional[int] = None
        self._expired_at: Optional[int] = None   # the clock reading of the last `_expire`
        self.unknown: Dict[str, int] = {}
        self._sizes_warned: Dict[str, Set[Tuple[int, int]]] = {}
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
        st.arrived(frame, now_ns)
        sensor.last_seen_ns = now_ns
        size = self.sizes.get(frame.sensor_id)
        if size is not None and (frame.width, frame.height) != size:
            st.wrong_size += 1
            self._warn_size(frame, size)
            return False
        capture = int(frame.capture_ns)
        if capture > now_ns + self.future_tolerance_ns:
            st.future += 1
            return False
        captures = sensor.captures
        at = bisect.bisect_left(captures, capture)
        if capture == sensor.last_used_ns or (at < len(captures) and captures[at] == capture):
            st.duplicate += 1
            return False
        if sensor.last_used_ns is not None and capture < sensor.last_used_ns:
            st.out_of_order += 1
            return False
        if self._last_set_ns is not None and capture <= self._last_set_ns:
            st.late += 1
            return False
        if at < len(captures):
            st.out_of_order += 1
        if sensor.newest_ns is not None and capture > sensor.newest_ns:
            sensor.intervals.append(capture - sensor.newest_ns)
        sensor.newest_ns = capture if sensor.newest_ns is None else max(sensor.newest_ns, capture)
        captures.insert(at, capture)
        sensor.frames.insert(at, frame)
        sensor.arrivals.insert(at, now_ns)
        if len(captures) > self.max_pending:
            sensor.discard(1)
            st.superseded += 1
        return True

    def _expire(self, now_ns: int) -> None:
        """Sensors silent for longer than sensor_timeout_ns become inactive. Once per clock reading: at the same
        `now_ns` again none can have expired since (pushes only refresh sensors), so the pushes of a frame
        set's sensors cost O(1) each, not O(sensors)."""
        if now_ns == self._expired_at:
            return
        self._expired_at = now_ns
        for sensor in self._sensors.values():
            if sensor.last_seen_ns is None:
                sensor.last_seen_ns = now_ns
            elif sensor.active and now_ns - sensor.last_seen_ns > self.sensor_timeout_ns:
                sensor.active = False
                sensor.stats.timeouts += 1
                sensor.stats.superseded += len(sensor.captures)
                sensor.discard(len(sensor.captures))

    def _warn_size(self, frame: Frame2D, calibrated: Tuple[int, int]) -> None:
        """A warning the first time a sensor sends frames of a size (the counter alone hides a sensor that
        never gets into a set), for its first `_SIZES_WARNED` sizes (a sensor changing sizes cannot flood the log)."""
        got = (frame.width, frame.height)
        warned = self._sizes_warned.setdefault(frame.sensor_id, set())
        if got in warned or len(warned) >= _SIZES_WARNED:
            return
        warned.add(got)
        LOG.warning("sensor %s sends %dx%d frames but its calibration is %dx%d: they are dropped (wrong_size); run "
                    "it at the calibrated size (its camera.width / camera.height), or fit the calibration to the "
                    "images it sends (`edgepose calibration convert CAL OUT --videos DIR` for recorded videos)",
                    frame.sensor_id, got[0], got[1], calibrated[0], calibrated[1])

    def pop(self, now_ns: int, *, flush: bool = False) -> Optional[FrameSet]:
        """The next frame set if one is ready at `now_ns` (or any pending one with `flush`), else None."""
        self._expire(now_ns)
        active = [(sid, s) for sid, s in self._sensors.items() if s.active]
        waiting = [s for _, s in active if s.captures]
        if not waiting:
            return None
        sensors = [s for _, s in active]
        first = waiting[0].captures[0]
        if len(waiting) == len(sensors) and all(s.captures[0] == first for s in sensors):
            pivot_sensor, pivot = waiting[0], first
            choice = [0] * len(sensors)     # simultaneous captures (triggered cameras, replay): the set is exact
        else:
            # A sensor that skipped a capture does not set the pivot: its frame belongs to a later set, and the
            # others' frames of the skipped instant still go out.
            pivot_sensor = max([s for s in waiting if not s.skipped()] or waiting, key=lambda s: s.captures[0])
            pivot = pivot_sensor.captures[0]
            before, after = self._options(sensors, pivot_sensor, pivot)
            if not (flush or now_ns - pivot_sensor.arrivals[0] >= self.max_wait_ns
                    or self._settled(sensors, pivot_sensor, pivot, before, after)):
                return None
            choice = self._choose(before, after)
        frames, left_out = {}, []
        for (sid, sensor), chosen in zip(active, choice):
            st = sensor.stats
            if chosen < 0:   # nothing within max_skew of the pivot: older frames can never be used
                left_out.append(sid)
                stale = bisect.bisect_left(sensor.captures, pivot - self.max_skew_ns)
                st.left_out += stale
                sensor.discard(stale)
                continue
            capture = sensor.captures[chosen]
            frames[sid] = sensor.frames[chosen]
            st.used += 1
            st.superseded += chosen
            st.skew_sum_ns += abs(capture - pivot)
            st.skew_max_ns = max(st.skew_max_ns, abs(capture - pivot))
            sensor.last_used_ns = capture
            sensor.discard(chosen + 1)
        self._last_set_ns = pivot
        self.sets += 1
        return FrameSet(time_ns=pivot, frames=frames, left_out=tuple(left_out))

    def _options(self, sensors: List[_Sensor], pivot_sensor: _Sensor, pivot: int):
        """Per sensor its pending frame just before (or at) and just after the pivot within max_skew, each as
        (distance, index) or None; a frame after the pivot at least as close to the pivot sensor's next capture
        belongs to the next set."""
        lo, hi = pivot - self.max_skew_ns, pivot + self.max_skew_ns
        following = self._following(pivot_sensor)
        if following is not None:
            hi = min(hi, (pivot + following - 1) // 2)
        before, after = [], []
        for sensor in sensors:
            captures = sensor.captures
            i = bisect.bisect_right(captures, pivot)
            before.append((pivot - captures[i - 1], i - 1) if i and captures[i - 1] >= lo else None)
            after.append((captures[i] - pivot, i) if i < len(captures) and captures[i] <= hi else None)
        return before, after

    def _settled(self, sensors: List[_Sensor], pivot_sensor: _Sensor, pivot: int, before, after) -> bool:
        """Whether no later frame can give a set with more sensors or a smaller spread around the pivot: each
        sensor without a pending frame after it gets its earliest possible next capture as a hypothetical
        frame (a later one would be farther), and the best set with those must be no better. A hypothetical
        frame at least as close to the pivot sensor's next capture belongs to the next set: a slower sensor
        does not hold back (and so drop) the sets of the faster ones between its frames."""
        hypothetical, changed = list(after), False
        following = self._following(pivot_sensor)
        for k, sensor in enumerate(sensors):
            if sensor.captures and sensor.captures[-1] >= pivot:
                continue
            earliest = sensor.next_capture()
            if earliest is None:
                return False
            if following is not None and earliest - pivot >= following - earliest:
                continue
            if earliest - pivot <= self.max_skew_ns:
                hypothetical[k], changed = (max(earliest - pivot, 0), -1), True
        if not changed:
            return True
        now, later = self._best(before, after), self._best(before, hypothetical)
        return (now[0], now[1]) <= (later[0], later[1])

    @staticmethod
    def _following(pivot_sensor: _Sensor) -> Optional[int]:
        """The pivot sensor's next capture: pending, or the earliest it can be (None while unknown)."""
        return pivot_sensor.captures[1] if len(pivot_sensor.captures) > 1 else pivot_sensor.next_capture()

    @staticmethod
    def _best(before, after) -> Tuple[int, int, int, int]:
        """(sensors missing, spread, bound after, bound before) of the set of least spread around the pivot
        from the options of ``_options``: sensors with both options take the later frame in order of its
        distance; after the k nearest, the spread is the largest distance after plus the largest distance
        before among the rest, and the best k fixes both bounds (the smallest k on a tie)."""
        missing = sum(a is None and b is None for a, b in zip(after, before))
        spread_after = max((a[0] for a, b in zip(after, before) if b is None and a is not None), default=0)
        spread_before = max((b[0] for a, b in zip(after, before) if a is None and b is not None), default=0)
        both = sorted((a[0], b[0]) for a, b in zip(after, before) if a is not None and b is not None)
        rest = [0] * (len(both) + 1)     # rest[k]: the largest distance before among both[k:]
        for k in range(len(both) - 1, -1, -1):
            rest[k] = max(rest[k + 1], both[k][1])
        spreads = [max(spread_after, both[k - 1][0] if k else 0) + max(spread_before, rest[k])
                   for k in range(len(both) + 1)]
        k = spreads.index(min(spreads))
        return missing, spreads[k], max(spread_after, both[k - 1][0] if k else 0), max(spread_before, rest[k])

    def _choose(self, before, after) -> List[int]:
        """Per sensor the index of its pending frame that goes into the set with the pivot, or -1: the set of
        least spread (``_best``); among choices of equal spread each sensor takes its closer frame, the
        earlier one on a tie."""
        _, _, bound_after, bound_before = self._best(before, after)
        chosen = []
        for a, b in zip(after, before):
            fits_after = a is not None and a[0] <= bound_after
            fits_before = b is not None and b[0] <= bound_before
            if fits_before and (not fits_after or b[0] <= a[0]):
                chosen.append(b[1])
            elif fits_after:
                chosen.append(a[1])
            else:
                chosen.append(-1)
        return chosen
