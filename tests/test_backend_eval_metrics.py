"""The goals' metrics on hand-built cases: false positives per frame, identity switches, NEES, and the
covariances of the JSON lines read back."""
import json

import numpy as np
import pytest
from edgepose.backend.evaluate import EvaluationError, evaluate_scene, read_frames_jsonl
from edgepose.backend.jsonl import JsonlWriter
from edgepose.backend.metrics import identity_switches, nees
from edgepose.backend.synthetic import TEMPLATE
from edgepose.proto.wire import Skeletons3D


def _two_persons(frames: int) -> np.ndarray:
    return np.stack([np.stack([TEMPLATE, TEMPLATE + [2.0, 0.0, 0.0]])] * frames)


def test_false_positives_are_predictions_matched_to_no_person_within_the_gate():
    gt = _two_persons(4)
    far = TEMPLATE + [10.0, 0.0, 0.0]
    near_miss = TEMPLATE + [0.0, 0.0, 0.3]  # 0.3 m off: within a 0.5 m gate, outside a 0.2 m one
    poses = {0: gt[0], 1: np.stack([gt[1, 0], far]), 2: np.stack([gt[2, 0], gt[2, 1], far, far]),
             3: np.stack([near_miss])}
    result = evaluate_scene(poses, gt, match_m=0.5)
    assert result["false_positives_per_frame"] == pytest.approx((0 + 1 + 2 + 0) / 4)
    assert result["recall"] == pytest.approx((2 + 1 + 2 + 1) / 8)
    assert evaluate_scene(poses, gt, match_m=0.2)["false_positives_per_frame"] == pytest.approx(4 / 4)


def test_identity_switches_count_changes_of_the_matched_id():
    assert identity_switches([{0: 5, 1: 6}, {0: 5, 1: 6}, {0: 6, 1: 5}]) == 2
    # Unmatched frames neither count nor reset: 5, (lost), 5 is no switch; 5, (lost), 7 is one.
    assert identity_switches([{0: 5}, {}, {0: 5}, {}, {0: 7}]) == 1
    assert identity_switches([]) == 0


def test_identity_switches_from_the_evaluation_with_swapped_ids():
    gt = _two_persons(3)
    poses = {f: gt[f] for f in range(3)}
    ids = {0: np.array([1, 2]), 1: np.array([1, 2]), 2: np.array([2, 1])}
    assert evaluate_scene(poses, gt, ids=ids)["identity_switches"] == 2
    assert "identity_switches" not in evaluate_scene(poses, gt)


def test_nees_by_hand_and_on_draws_from_the_covariance():
    assert nees(np.array([[1.0, 0.0, 0.0]]), np.diag([4.0, 1.0, 1.0])[None]) == pytest.approx(1 / 12)
    assert nees(np.array([[0.0, 3.0, 0.0], [np.nan, 0, 0]]), np.stack([np.eye(3), np.eye(3)])) == pytest.approx(3.0)
    assert np.isnan(nees(np.zeros((1, 3)), np.zeros((1, 3, 3))))     # singular: no entry
    rng = np.random.RandomState(0)
    A = rng.normal(size=(3, 3))
    cov = A @ A.T + 0.1 * np.eye(3)
    errors = rng.multivariate_normal(np.zeros(3), cov, 20000)
    assert nees(errors, np.broadcast_to(cov, (20000, 3, 3))) == pytest.approx(1.0, abs=0.03)
    assert nees(errors, np.broadcast_to(4 * cov, (20000, 3, 3))) == pytest.approx(0.25, abs=0.01)


def test_published_covariances_round_trip_and_give_the_nees(tmp_path):
    gt = _two_persons(2)
    offset = np.array([0.02, 0.0, 0.0])
    sigma2 = 0.01 ** 2
    cov = np.tile([sigma2, 0, 0, sigma2, 0, sigma2], (2, 17, 1))
    conf = np.ones((2, 17))
    conf[1, 4] = 0.0
    path = tmp_path / "poses.jsonl"
    writer = JsonlWriter(str(path))
    for f in range(2):
        writer.write(Skeletons3D(time_ns=1, capture_ns={}, ids=np.array([7, 8]), joints=gt[f] + offset, cov=cov,
                                 conf=conf), frame=f, t=f / 30.0)
    writer.close()
    frames = read_frames_jsonl(str(path))
    np.testing.assert_allclose(frames[1].cov[0, 0], cov[0, 0])
    assert np.isnan(frames[1].cov[1, 4]).all() and list(frames[0].ids) == [7, 8]
    result = evaluate_scene({f: p.joints for f, p in frames.items()}, gt, cov={f: p.cov for f, p in frames.items()})
    assert result["nees"] == pytest.approx((0.02 ** 2 / sigma2) / 3) and result["nees_joints"] == 2 * (34 - 1)


def test_by_time_a_frame_two_sets_round_onto_keeps_the_nearer_and_says_so(tmp_path, caplog):
    """By time (`--by-time`) a late frame set can round onto its predecessor's frame: the later one replaced the
    earlier silently, whichever was nearer the frame's time."""
    person = {"id": 0, "joints": [[0, 0, 0]] * 17}
    path = tmp_path / "poses.jsonl"
    times = (0.0, 0.012, 0.034, 0.05, 0.06)   # frames 0, 0 (farther than the first), 1, 2, 2 (nearer than the one before)
    lines = [{"frame": k, "t": t, "persons": [dict(person, id=k)]} for k, t in enumerate(times)]
    path.write_text("".join(json.dumps(line) + "\n" for line in lines))
    with caplog.at_level("WARNING", logger="edgepose.backend.evaluate"):
        frames = read_frames_jsonl(str(path), fps=30.0)
    assert {f: int(p.ids[0]) for f, p in frames.items()} == {0: 0, 1: 2, 2: 4}
    assert [r.getMessage() for r in caplog.records] == [
        f"{path}: 2 frame set(s) rounded onto a frame another set had (by time at 30 fps): each such frame keeps "
        "the set nearest its time"]


@pytest.mark.parametrize("t", ["true", "NaN", "Infinity", '"0.1"'])
def test_by_time_a_time_that_is_no_finite_number_names_the_line(tmp_path, t):
    path = tmp_path / "poses.jsonl"
    path.write_text('{"frame": 0, "t": %s, "persons": []}\n' % t)
    with pytest.raises(EvaluationError, match=r"poses.jsonl:1: frames by time need a finite number 't'"):
        read_frames_jsonl(str(path), fps=30.0)


def test_a_malformed_covariance_names_the_line(tmp_path):
    path = tmp_path / "bad.jsonl"
    person = {"id": 0, "joints": [[0, 0, 0]] * 17, "cov": [[1, 0, 0]] * 17}
    path.write_text(json.dumps({"frame": 0, "t": 0.0, "persons": [person]}) + "\n")
    with pytest.raises(EvaluationError, match=r"bad.jsonl:1: cov 0 must be \[xx, xy, xz, yy, yz, zz\]"):
        read_frames_jsonl(str(path))
