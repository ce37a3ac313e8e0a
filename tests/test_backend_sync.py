"""FrameSync: frame sets of the closest captures, skew bound, waiting, late/duplicate/out-of-order frames, timeouts."""
import numpy as np
import pytest
from edgepose.backend.sync import FrameSync
from edgepose.proto.wire import Frame2D, Persons2D

MS = 1_000_000


def frame(sensor: str, capture_ms: float, seq: int = 0) -> Frame2D:
    capture = int(round(capture_ms * MS))
    return Frame2D(sensor_id=sensor, seq=seq, capture_ns=capture, send_ns=capture, width=640, height=480,
                   config_version=1, model_set_id=0, stage_ms={}, feedback_age_ns=None,
                   persons=Persons2D.empty())


def captures(fs):
    return {sid: f.capture_ns // MS for sid, f in fs.frames.items()}


def test_a_set_goes_out_when_no_later_frame_can_be_closer():
    sync = FrameSync(["a", "b", "c"])
    assert sync.push(frame("a", 1000), now_ns=1001 * MS)
    assert sync.push(frame("b", 1010), now_ns=1011 * MS)
    assert sync.pop(now_ns=1012 * MS) is None
    sync.push(frame("c", 1020), now_ns=1021 * MS)
    # Pivot 1020 (c): a's and b's next frames could be closer to it, and nothing tells when they come.
    assert sync.pop(now_ns=1021 * MS) is None
    sync.push(frame("a", 1025), now_ns=1026 * MS)
    assert sync.pop(now_ns=1026 * MS) is None             # b still might be
    sync.push(frame("b", 1043), now_ns=1044 * MS)
    fs = sync.pop(now_ns=1044 * MS)
    assert captures(fs) == {"a": 1025, "b": 1010, "c": 1020}
    assert fs.time_ns == 1020 * MS and fs.left_out == ()
    assert sync.pop(now_ns=1044 * MS) is None
    assert sync.stats()["a"].mean_skew_ms == pytest.approx(5.0) and sync.stats()["a"].superseded == 1


def test_sets_of_sensors_at_one_rate_go_out_when_their_last_frame_arrives():
    sync = FrameSync(["a", "b", "c"], max_wait_ns=100 * MS)
    emitted = []
    for k in range(10):
        for sensor, phase, latency in (("a", 0, 2), ("b", 10, 5), ("c", 20, 1)):
            capture = 1000 + 33 * k + phase
            sync.push(frame(sensor, capture, seq=k), now_ns=(capture + latency) * MS)
            fs = sync.pop(now_ns=(capture + latency) * MS)
            if fs is not None:
                emitted.append((k, sensor, {f.seq for f in fs.frames.values()}))
    # Once each sensor's frame interval is known, set k leaves with c's frame k, the last to arrive: a's
    # next frame, 13 ms after the pivot, would make the spread 23 ms instead of 20.
    assert emitted[-9:] == [(k, "c", {k}) for k in range(1, 10)]


def test_camera_older_than_newest_by_more_than_max_skew_is_left_out():
    sync = FrameSync(["a", "b"], max_skew_ns=67 * MS)
    sync.push(frame("a", 1000), now_ns=1000 * MS)
    sync.push(frame("b", 1068), now_ns=1069 * MS)
    fs = sync.pop(now_ns=1069 * MS, flush=True)
    assert captures(fs) == {"b": 1068} and fs.left_out == ("a",)
    assert sync.stats()["a"].left_out == 1
    # 67 ms exactly is still inside the bound.
    sync.push(frame("a", 1100), now_ns=1100 * MS)
    sync.push(frame("b", 1167), now_ns=1167 * MS)
    assert captures(sync.pop(now_ns=1167 * MS, flush=True)) == {"a": 1100, "b": 1167}


def test_incomplete_set_waits_at_most_max_wait():
    sync = FrameSync(["a", "b"], max_skew_ns=67 * MS, max_wait_ns=50 * MS)
    sync.push(frame("a", 1000), now_ns=1005 * MS)
    assert sync.pop(now_ns=1054 * MS) is None
    fs = sync.pop(now_ns=1055 * MS)
    assert captures(fs) == {"a": 1000} and fs.left_out == ("b",)


def test_duplicate_out_of_order_and_late_messages_are_counted_and_dropped():
    sync = FrameSync(["a", "b"])
    sync.push(frame("a", 1000, seq=1), now_ns=1000 * MS)
    assert not sync.push(frame("a", 1000, seq=1), now_ns=1001 * MS)          # duplicate, buffered
    sync.push(frame("b", 1005), now_ns=1006 * MS)
    assert captures(sync.pop(now_ns=1006 * MS, flush=True)) == {"a": 1000, "b": 1005}
    assert not sync.push(frame("a", 1000, seq=1), now_ns=1007 * MS)          # duplicate, already used
    assert not sync.push(frame("a", 990), now_ns=1008 * MS)                  # older than the last used
    assert not sync.push(frame("b", 1003), now_ns=1009 * MS)                 # older than b's last used
    assert not sync.push(frame("a", 1004), now_ns=1009 * MS)                 # newer than a's, its set is gone
    st = sync.stats()
    assert (st["a"].duplicate, st["a"].out_of_order, st["a"].late) == (2, 1, 1)
    assert st["b"].out_of_order == 1
    # Out of order within the buffer: inserted in place, counted, the closest to the pivot is used.
    sync.push(frame("a", 1040), now_ns=1041 * MS)
    assert sync.push(frame("a", 1030), now_ns=1042 * MS)
    sync.push(frame("b", 1036), now_ns=1043 * MS)
    assert captures(sync.pop(now_ns=1043 * MS)) == {"a": 1040, "b": 1036}
    assert sync.stats()["a"].out_of_order == 2 and sync.stats()["a"].superseded == 1


def test_set_times_only_increase():
    sync = FrameSync(["a", "b"], max_wait_ns=10 * MS)
    rng = np.random.RandomState(3)
    times = []
    for k in range(300):
        sensor = "ab"[rng.randint(2)]
        capture = 1000 + k * 5 + rng.randint(-60, 60)
        sync.push(frame(sensor, capture), now_ns=(1000 + k * 5) * MS)
        fs = sync.pop(now_ns=(1000 + k * 5) * MS)
        if fs is not None:
            times.append(fs.time_ns)
            assert all(abs(fs.time_ns - f.capture_ns) <= sync.max_skew_ns for f in fs.frames.values())
    assert len(times) > 50 and np.all(np.diff(times) > 0)


def test_silent_sensor_is_dropped_after_timeout_and_rejoins():
    sync = FrameSync(["a", "b"], sensor_timeout_ns=500 * MS, max_wait_ns=67 * MS)
    for t in (0, 33):
        sync.push(frame("a", 1000 + t), now_ns=(1000 + t) * MS)
        sync.push(frame("b", 1000 + t), now_ns=(1000 + t) * MS)
        assert len(sync.pop(now_ns=(1000 + t) * MS).frames) == 2
    # b goes silent: until the timeout a's frames wait max_wait, after it they go out at once.
    sync.push(frame("a", 1100), now_ns=1100 * MS)
    assert sync.pop(now_ns=1100 * MS) is None
    assert sync.pop(now_ns=1167 * MS).left_out == ("b",)
    sync.push(frame("a", 1600), now_ns=1600 * MS)
    fs = sync.pop(now_ns=1600 * MS)
    assert captures(fs) == {"a": 1600} and fs.left_out == ()
    assert sync.active() == ("a",) and sync.stats()["b"].timeouts == 1
    # b comes back: it is waited for again.
    sync.push(frame("a", 1633), now_ns=1633 * MS)
    sync.push(frame("b", 1640), now_ns=1641 * MS)
    assert captures(sync.pop(now_ns=1641 * MS)) == {"a": 1633, "b": 1640}
    assert sync.stats()["b"].rejoins == 1 and sync.active() == ("a", "b")


def test_unknown_sensor_and_future_stamps_are_counted_and_dropped():
    sync = FrameSync(["a"], future_tolerance_ns=1000 * MS)
    assert not sync.push(frame("intruder", 1000), now_ns=1000 * MS)
    assert not sync.push(frame("intruder", 1001), now_ns=1000 * MS)
    assert not sync.push(frame("a", 2001), now_ns=1000 * MS)
    assert sync.unknown == {"intruder": 2} and sync.stats()["a"].future == 1
    assert sync.pop(now_ns=1000 * MS, flush=True) is None


def test_frames_of_another_image_size_are_counted_dropped_and_warned_of_once_per_size(caplog):
    sync = FrameSync(["a"], sizes={"a": (640, 480)})
    with caplog.at_level("WARNING", logger="edgepose.backend.sync"):
        assert not sync.push(frame("a", 1000)._replace(width=1280, height=720), now_ns=1000 * MS)
        assert not sync.push(frame("a", 1000.5)._replace(width=1280, height=720), now_ns=1000 * MS)
        assert not sync.push(frame("a", 1000.7)._replace(width=320, height=240), now_ns=1000 * MS)
        for width in range(10, 20):   # a sensor changing sizes: three are warned of
            assert not sync.push(frame("a", 1000.8)._replace(width=width), now_ns=1000 * MS)
    assert sync.push(frame("a", 1001), now_ns=1001 * MS)
    assert sync.stats()["a"].wrong_size == 13
    warned = [r.getMessage() for r in caplog.records]
    assert len(warned) == 3, warned
    assert "sensor a sends 1280x720 frames but its calibration is 640x480" in warned[0]
    assert "320x240" in warned[1] and "calibration convert" in warned[1]


def test_sensor_never_heard_from_is_waited_for_until_the_timeout():
    sync = FrameSync(["a", "b"], sensor_timeout_ns=200 * MS, max_wait_ns=50 * MS)
    sync.pop(now_ns=1000 * MS)                       # the clock starts
    sync.push(frame("a", 1010), now_ns=1010 * MS)
    assert sync.pop(now_ns=1059 * MS) is None         # b still counts as active: a waits
    assert sync.pop(now_ns=1060 * MS).left_out == ("b",)
    sync.push(frame("a", 1250), now_ns=1250 * MS)
    assert sync.pop(now_ns=1250 * MS).left_out == ()  # b timed out: no waiting
    assert sync.stats()["b"].timeouts == 1 and sync.stats()["b"].rejoins == 0


def test_bad_parameters_name_the_fix():
    with pytest.raises(ValueError, match="each once"):
        FrameSync(["a", "a"])
    with pytest.raises(ValueError, match="positive"):
        FrameSync(["a"], sensor_timeout_ns=0)


def _stream(sync, streams, frames, jitter_ms=0.0, seed=0):
    """Push `frames` frames of each (sensor, period_ms, phase_ms, latency_ms) in order of arrival, popping
    after each arrival; returns the emitted sets."""
    rng = np.random.RandomState(seed)
    arrivals = []
    for sensor, period, phase, latency in streams:
        for k in range(frames):
            capture = 1000 + phase + k * period
            arrivals.append((capture + latency + rng.uniform(0, jitter_ms), sensor, capture, k))
    sets = []
    for arrival, sensor, capture, k in sorted(arrivals):
        sync.push(frame(sensor, capture, seq=k), now_ns=int(arrival * MS))
        sets += _pop_all(sync, int(arrival * MS))
    return sets + _pop_all(sync, int((arrival + 1000) * MS))   # the last set waits max_wait: nothing follows


def _pop_all(sync, now_ns):
    sets = []
    fs = sync.pop(now_ns=now_ns)
    while fs is not None:
        sets.append(fs)
        fs = sync.pop(now_ns=now_ns)
    return sets


def test_unequal_latencies_pair_frame_k_with_frame_k_and_drop_nothing():
    # The review's case: two 30 Hz sensors in phase, 10 ms and 45 ms latency.
    sync = FrameSync(["a", "b"], max_skew_ns=67 * MS, max_wait_ns=100 * MS)
    sets = _stream(sync, [("a", 1000 / 30, 0.0, 10.0), ("b", 1000 / 30, 0.0, 45.0)], frames=60)
    assert len(sets) == 60
    assert all(fs.frames["a"].seq == fs.frames["b"].seq for fs in sets)
    assert all(st.used == 60 and st.dropped == 0 and st.late == 0 for st in sync.stats().values())
    assert max(st.skew_max_ns for st in sync.stats().values()) <= 1


def test_jitter_and_phase_offsets_choose_the_closest_captures():
    # Three sensors at 30 Hz with phase offsets up to 12 ms and latencies 5-60 ms plus up to 20 ms jitter.
    streams = [("a", 1000 / 30, 0.0, 5.0), ("b", 1000 / 30, 7.0, 60.0), ("c", 1000 / 30, -12.0, 30.0)]
    sync = FrameSync(["a", "b", "c"], max_skew_ns=67 * MS, max_wait_ns=120 * MS)
    sets = _stream(sync, streams, frames=90, jitter_ms=20.0, seed=4)
    assert len(sets) == 90
    # Each set holds frame k of every sensor: the captures within 19 ms of each other, never a neighbour 33 ms off.
    assert all(len({f.seq for f in fs.frames.values()}) == 1 and len(fs.frames) == 3 for fs in sets)
    assert all(st.dropped == 0 and st.used == 90 for st in sync.stats().values())


def test_a_later_closer_partner_is_waited_for():
    sync = FrameSync(["a", "b"], max_skew_ns=67 * MS, max_wait_ns=100 * MS)
    sync.push(frame("a", 1000), now_ns=1001 * MS)
    sync.push(frame("b", 970), now_ns=1002 * MS)        # b's older frame: 30 ms before a's
    assert sync.pop(now_ns=1002 * MS) is None            # b's next frame may be closer to a's
    sync.push(frame("b", 1003), now_ns=1040 * MS)
    fs = sync.pop(now_ns=1040 * MS)
    assert captures(fs) == {"a": 1000, "b": 1003}
    assert sync.stats()["b"].superseded == 1 and sync.stats()["b"].dropped == 1


def test_a_missing_sensor_is_waited_for_max_wait_then_left_out():
    sync = FrameSync(["a", "b", "c"], max_skew_ns=67 * MS, max_wait_ns=80 * MS)
    sync.push(frame("a", 1000), now_ns=1010 * MS)
    sync.push(frame("b", 1002), now_ns=1040 * MS)
    assert sync.pop(now_ns=1089 * MS) is None            # the pivot (b's frame) arrived at 1040
    fs = sync.pop(now_ns=1120 * MS)
    assert captures(fs) == {"a": 1000, "b": 1002} and fs.left_out == ("c",)
    # c's frame of that set comes too late: counted, and not in any later set.
    assert not sync.push(frame("c", 1001), now_ns=1121 * MS)
    assert sync.stats()["c"].late == 1
    sync.push(frame("a", 1033), now_ns=1130 * MS)
    sync.push(frame("b", 1035), now_ns=1131 * MS)
    sync.push(frame("c", 1034), now_ns=1132 * MS)
    assert captures(sync.pop(now_ns=1132 * MS, flush=True)) == {"a": 1033, "b": 1035, "c": 1034}


def test_the_spread_is_minimised_over_frames_before_and_after_the_pivot():
    sync = FrameSync(["p", "x", "y"], max_skew_ns=67 * MS)
    sync.push(frame("p", 1000), now_ns=1100 * MS)
    for sensor, before, after in (("x", 990, 1004), ("y", 996, 1030)):
        sync.push(frame(sensor, before), now_ns=1100 * MS)
        sync.push(frame(sensor, after), now_ns=1100 * MS)
    # x: 990 or 1004, y: 996 or 1030 around the pivot 1000: {1004, 996} spans 8 ms, the least.
    assert captures(sync.pop(now_ns=1100 * MS)) == {"p": 1000, "x": 1004, "y": 996}
    assert sync.stats()["x"].superseded == 1 and sync.stats()["y"].superseded == 0


def test_a_slower_sensor_does_not_hold_back_the_sets_between_its_frames():
    # Two sensors at 30 Hz, one at 15 Hz, in phase: every 30 Hz frame goes out in its own set, the 15 Hz
    # frames with the 30 Hz frames of their capture time, each set when its last frame arrives.
    streams = [("a", 1000 / 30, 0.0, 5.0), ("b", 1000 / 30, 0.0, 12.0), ("slow", 1000 / 15, 0.0, 20.0)]
    sync = FrameSync(["a", "b", "slow"], max_skew_ns=67 * MS, max_wait_ns=100 * MS)
    arrivals = sorted((1000 + k * period + latency, sensor, 1000 + k * period, k)
                      for sensor, period, _, latency in streams for k in range(60 if period < 40 else 30))
    sets, waited = [], []
    for arrival, sensor, capture, k in arrivals:
        sync.push(frame(sensor, capture, seq=k), now_ns=int(arrival * MS))
        for fs in _pop_all(sync, int(arrival * MS)):
            sets.append(fs)
            waited.append(arrival - fs.time_ns / MS)
    # Until the slow sensor's frame interval is known (its second frame), frame 1 of the fast ones waits for
    # it and is superseded by frame 2; from then on nothing is dropped.
    assert [fs.frames["a"].seq for fs in sets] == [0] + list(range(2, 60))
    assert all(fs.frames["b"].seq == fs.frames["a"].seq for fs in sets)
    assert [fs.frames["slow"].seq for fs in sets if "slow" in fs.frames] == list(range(30))
    assert all(("slow" in fs.frames) == (fs.frames["a"].seq % 2 == 0) for fs in sets)
    assert max(waited[2:]) <= 20.0 + 1e-6   # never longer than the largest latency
    assert [sync.stats()[s].dropped for s in ("a", "b", "slow")] == [1, 1, 0]


def test_a_skipped_capture_costs_only_that_sensor_its_frame():
    # Three sensors at 30 Hz in phase; c (the fastest link) skips captures 10 and 20 (a busy sensor).
    period = 1000 / 30
    arrivals = sorted((1000 + k * period + latency, sensor, 1000 + k * period, k)
                      for sensor, latency in (("a", 5.0), ("b", 10.0), ("c", 2.0)) for k in range(40)
                      if not (sensor == "c" and k in (10, 20)))
    sync = FrameSync(["a", "b", "c"], max_skew_ns=67 * MS, max_wait_ns=100 * MS)
    sets = []
    for arrival, sensor, capture, k in arrivals:
        sync.push(frame(sensor, capture, seq=k), now_ns=int(arrival * MS))
        sets += _pop_all(sync, int(arrival * MS))
    assert [fs.frames["a"].seq for fs in sets] == list(range(40))
    assert all(len({f.seq for f in fs.frames.values()}) == 1 for fs in sets)
    assert [k for k, fs in enumerate(sets) if "c" not in fs.frames] == [10, 20]
    assert [sync.stats()[s].dropped for s in "abc"] == [0, 0, 0]


def test_clock_offset_estimate_is_the_smallest_lag_of_the_window():
    """A sensor whose clock runs 40 ms behind the backend's, with transit of 1 to 9 ms: the estimate is the
    offset plus the shortest transit, for every frame received, dropped ones too."""
    sync = FrameSync(["a", "b"])
    assert sync.stats()["a"].clock_offset_ms is None
    transits_ms = [5, 1, 9, 3]
    for k, transit in enumerate(transits_ms):
        sent_ms = 1000 + 33 * k          # on the sensor's clock
        sync.push(frame("a", sent_ms), now_ns=(sent_ms + 40 + transit) * MS)
    assert sync.stats()["a"].clock_offset_ms == pytest.approx(40 + min(transits_ms))
    sync.push(frame("a", 1000), now_ns=int(1040.5 * MS))   # a duplicate: dropped, its lag still counts
    assert sync.stats()["a"].duplicate == 1
    assert sync.stats()["a"].clock_offset_ms == pytest.approx(40.5)
    assert sync.stats()["b"].clock_offset_ms is None
