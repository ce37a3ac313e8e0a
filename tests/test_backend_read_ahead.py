"""Replay's fast path: the read-ahead worker (order, errors, early stop, in a real forked process and a thread),
and the vectorised pieces held to the per-view, per-matrix arithmetic they replace, bit for bit (the replay's
output must not change): the feedback fusion's kernels against numpy's np.linalg.inv and np.einsum, one frame's
detections against persons_from_keypoints per view, and the feedback fusion of all views against one view at
a time; a frame of detections survives the process queue's pickling unchanged; the background JSON lines writer
writes the bytes of the plain one and reports what goes wrong."""
import pickle

import numpy as np
import pytest
from edgepose.backend.detections import DetectionsError, ViewDetections, persons_from_keypoints
from edgepose.backend.read_ahead import ReadAhead
from edgepose.backend.replay import fuse_feedback, fuse_feedback_views
from edgepose.proto.wire import Persons2D


def _frames(count, fail_at=None):
    for k in range(count):
        if k == fail_at:
            raise DetectionsError(f"/recording/cam3_json/cam3_{k:012d}_keypoints.json: not an OpenPose file")
        yield {"k": k, "data": np.full(1000, float(k))}


@pytest.mark.parametrize("kind", ["process", "thread", "inline"])
def test_frames_come_in_order(kind):
    with ReadAhead(_frames(40), 40, kind=kind, depth=3) as reader:
        got = [frame["k"] for frame in reader]
    assert got == list(range(40))
    assert reader.reading_s > 0                            # the reading time was summed
    assert (reader.waiting_s > 0) == (kind != "inline")   # only a worker's queue is waited on


@pytest.mark.parametrize("kind", ["process", "thread", "inline"])
def test_an_error_in_the_reader_is_raised_at_its_frame_with_the_file_name(kind):
    got = []
    with pytest.raises(DetectionsError, match="cam3_000000000007_keypoints.json"):
        with ReadAhead(_frames(20, fail_at=7), 20, kind=kind, depth=2) as reader:
            for frame in reader:
                got.append(frame["k"])
    assert got == list(range(7))


@pytest.mark.parametrize("kind", ["process", "thread"])
def test_stopping_early_ends_the_worker(kind):
    reader = ReadAhead(_frames(10_000), 10_000, kind=kind, depth=2)
    for frame in reader:
        if frame["k"] == 3:
            break
    reader.close()
    assert reader._worker is None


def test_a_recording_shorter_than_said_is_an_error():
    with pytest.raises(RuntimeError, match="ended after 5 of the 8 frames"):
        list(ReadAhead(_frames(5), 8, kind="process"))


def test_reader_settings_are_checked():
    with pytest.raises(ValueError, match="reader kind"):
        ReadAhead([], 0, kind="fibre")
    with pytest.raises(ValueError, match="depth"):
        ReadAhead([], 0, depth=0)


def test_the_box_iou_kernel_has_the_bits_of_numpy():
    """The replay's feedback matching: each view's detection boxes against its feedback boxes, in one kernel
    over all views, with the bits of the plain numpy formulation (and 0 beyond each view's own boxes)."""
    from edgepose.backend.replay import _box_iou
    rng = np.random.RandomState(3)
    counts = [(3, 2), (1, 4), (5, 5)]
    det = [np.sort(rng.uniform(0, 100, (n, 2, 2)), axis=1).reshape(n, 4)[:, [0, 2, 1, 3]] for n, _ in counts]
    fb = [np.sort(rng.uniform(0, 100, (k, 2, 2)), axis=1).reshape(k, 4)[:, [0, 2, 1, 3]] for _, k in counts]
    det[2][0] = [10.0, 10.0, 5.0, 20.0]   # an empty box: clipped to zero area
    iou = _box_iou(np.concatenate(det), np.cumsum([0] + [n for n, _ in counts]),
                   np.concatenate(fb), np.cumsum([0] + [k for _, k in counts]))
    for v, (a, b) in enumerate(zip(det, fb)):
        lo, hi = np.maximum(a[:, None, :2], b[None, :, :2]), np.minimum(a[:, None, 2:], b[None, :, 2:])
        inter = np.prod(np.clip(hi - lo, 0, None), axis=-1)
        area_a, area_b = (np.prod(np.clip(x[:, 2:] - x[:, :2], 0, None), axis=-1) for x in (a, b))
        want = inter / np.maximum(area_a[:, None] + area_b[None, :] - inter, 1e-9)
        assert np.array_equal(iou[v, :len(a), :len(b)], want)
        assert not iou[v, len(a):].any() and not iou[v, :, len(b):].any()
    assert (iou > 0).any()


def _keypoints(rng, persons):
    kp = np.concatenate([rng.uniform(0, 1900, (persons, 17, 2)), rng.uniform(-0.2, 1.0, (persons, 17, 1))], axis=-1)
    kp[..., 2] = np.clip(kp[..., 2], 0, None)
    if persons:
        kp[0, :, 2] = 0.0   # a person without a present joint is left out
    return kp


def test_a_frame_of_views_is_each_view_alone():
    rng = np.random.RandomState(5)
    views = [_keypoints(rng, n) for n in (3, 0, 5, 1, 0, 4)]
    names = [f"cam{v}" for v in range(len(views))]
    frame = ViewDetections.from_keypoints(names, views)
    assert list(frame) == names
    for name, kp in zip(names, views):
        alone = persons_from_keypoints(kp)
        for got, want in zip(frame[name], alone):
            assert got.dtype == want.dtype and np.array_equal(got, want)
    again = pickle.loads(pickle.dumps(frame))
    assert type(again) is ViewDetections and list(again) == names
    for name in names:
        assert all(np.array_equal(a, b) for a, b in zip(again[name], frame[name]))


def _feedback(rng, persons: Persons2D) -> Persons2D:
    """Feedback near the detections (some persons moved away, so that not all match), full covariances."""
    shift = np.where(rng.rand(len(persons.ids), 1) < 0.7, rng.normal(0, 3, (len(persons.ids), 1)), 400.0)
    cov = np.stack([rng.uniform(1, 30, persons.conf.shape), rng.uniform(-0.5, 0.5, persons.conf.shape),
                    rng.uniform(1, 30, persons.conf.shape)], axis=-1)
    return Persons2D(persons.boxes + shift[:, [0, 0, 0, 0]], persons.scores, persons.ids + 100,
                     persons.joints + shift[:, None], rng.uniform(0, 1, persons.conf.shape), cov)


def test_feedback_fused_for_all_views_is_each_view_alone():
    rng = np.random.RandomState(6)
    views = [_keypoints(rng, n) for n in (4, 0, 6, 2, 5)]
    frame = ViewDetections.from_keypoints([f"cam{v}" for v in range(len(views))], views)
    dets = list(frame.values())
    feedback = [_feedback(rng, d) if v != 3 else None for v, d in enumerate(dets)]
    together = fuse_feedback_views(dets, feedback)
    assert len(together) == len(dets)   # each view's, the one without feedback included
    for det, fb, fused in zip(dets, feedback, together):
        alone = det if fb is None else fuse_feedback(det, fb)
        assert all(np.array_equal(a, b) for a, b in zip(fused, alone))
    assert not np.array_equal(together[0].joints, dets[0].joints)   # feedback did move some joints


def _skeletons(rng, k):
    from edgepose.proto.wire import Skeletons3D
    persons = k % 4
    conf = rng.uniform(0, 1, (persons, 17)) * (rng.rand(persons, 17) > 0.2)
    return Skeletons3D(time_ns=10 ** 18 + k * 33_333_333, capture_ns={"cam1": 10 ** 18 + k}, ids=np.arange(persons),
                       joints=rng.normal(0, 2, (persons, 17, 3)), cov=rng.uniform(0, 1e-4, (persons, 17, 6)), conf=conf)


def test_the_background_writer_writes_the_same_bytes(tmp_path):
    from edgepose.backend.jsonl import BackgroundJsonlWriter, JsonlWriter
    rng = np.random.RandomState(7)
    sets = [_skeletons(rng, k) for k in range(200)]
    for name, kind in (("plain", JsonlWriter), ("background", BackgroundJsonlWriter)):
        writer = kind(str(tmp_path / f"{name}.jsonl"))
        for k, skeletons in enumerate(sets):
            writer.write(skeletons, frame=k, t=k / 30) if k % 2 else writer.write(skeletons)
        writer.close()
        assert writer.frames == 200
    assert (tmp_path / "plain.jsonl").read_bytes() == (tmp_path / "background.jsonl").read_bytes()


def test_the_background_writer_reports_a_full_disk_and_an_unwritable_path(tmp_path):
    from edgepose.backend.jsonl import BackgroundJsonlWriter
    with pytest.raises(ValueError, match="cannot write it"):
        BackgroundJsonlWriter(str(tmp_path / "no" / "such" / "folder.jsonl"))
    writer = BackgroundJsonlWriter("/dev/full")
    writer.write(_skeletons(np.random.RandomState(8), 1))
    with pytest.raises(ValueError, match="/dev/full.*No space left"):
        writer.close()
