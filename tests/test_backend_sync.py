"""FrameSync: frame sets by capture time, skew bound, late/duplicate/out-of-order frames, timeouts."""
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


def test_complete_set_goes_out_as_soon_as_every_sensor_has_a_frame():
    sync = FrameSync(["a", "b", "c"])
    assert sync.push(frame("a", 1000), now_ns=1001 * MS)
    assert sync.push(frame("b", 1010), now_ns=1011 * MS)
    assert sync.pop(now_ns=1012 * MS) is None
    sync.push(frame("c", 1020), now_ns=1021 * MS)
    fs = sync.pop(now_ns=1021 * MS)
    assert captures(fs) == {"a": 1000, "b": 1010, "c": 1020}
    assert fs.time_ns == 1020 * MS and fs.left_out == ()
    assert sync.pop(now_ns=1021 * MS) is None
    assert sync.stats()["a"].mean_skew_ms == pytest.approx(20.0)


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
    assert captures(sync.pop(now_ns=1167 * MS)) == {"a": 1100, "b": 1167}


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
    assert captures(sync.pop(now_ns=1006 * MS)) == {"a": 1000, "b": 1005}
    assert not sync.push(frame("a", 1000, seq=1), now_ns=1007 * MS)          # duplicate, already used
    assert not sync.push(frame("a", 990), now_ns=1008 * MS)                  # older than the last used
    assert not sync.push(frame("b", 1003), now_ns=1009 * MS)                 # older than b's last used
    assert not sync.push(frame("a", 1004), now_ns=1009 * MS)                 # newer than a's, its set is gone
    st = sync.stats()
    assert (st["a"].duplicate, st["a"].out_of_order, st["a"].late) == (2, 1, 1)
    assert st["b"].out_of_order == 1
    # Out of order within the buffer: inserted in place, counted, the newest is used.
    sync.push(frame("a", 1040), now_ns=1041 * MS)
    assert sync.push(frame("a", 1030), now_ns=1042 * MS)
    sync.push(frame("b", 1035), now_ns=1043 * MS)
    assert captures(sync.pop(now_ns=1043 * MS)) == {"a": 1040, "b": 1035}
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
            assert all(fs.time_ns - f.capture_ns <= sync.max_skew_ns for f in fs.frames.values())
    assert len(times) > 50 and np.all(np.diff(times) > 0)


def test_silent_sensor_is_dropped_after_timeout_and_rejoins():
    sync = FrameSync(["a", "b"], sensor_timeout_ns=500 * MS)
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


def test_frames_of_another_image_size_are_counted_and_dropped():
    sync = FrameSync(["a"], sizes={"a": (640, 480)})
    assert not sync.push(frame("a", 1000)._replace(width=1280, height=720), now_ns=1000 * MS)
    assert sync.push(frame("a", 1001), now_ns=1001 * MS)
    assert sync.stats()["a"].wrong_size == 1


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
