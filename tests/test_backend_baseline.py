"""The plain baseline: depth-weighted DLT against a brute-force minimiser, the worst view dropped, greedy
association, and `edgepose eval --baseline` on a recording in the simulator's layout."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from edgepose.backend.baseline import BaselineParams, associate_greedy, baseline_frame, depth_weighted_dlt
from edgepose.backend.noise_model import NoiseModel
from edgepose.backend.synthetic import look_at, observe, ring_rig, walking_persons
from edgepose.proto.camera import CameraRig
from helpers_geom import DATA, needs_data
from helpers_recording import noisy_keypoints, write_recording
from scipy.optimize import least_squares

pytestmark = pytest.mark.long_file   # tests/conftest.py: its file starts first in the parallel run


def _near_and_far_rig():
    """Two cameras 2 m from the origin and two 12 m away."""
    return CameraRig([look_at("near1", (2, 0, 1.5), (0, 0, 1)), look_at("near2", (0, 2, 1.5), (0, 0, 1)),
                      look_at("far1", (-12, 0, 1.5), (0, 0, 1)), look_at("far2", (0, -12, 1.5), (0, 0, 1))])


def test_depth_weighted_dlt_minimises_the_confidence_weighted_pixel_error():
    rig = _near_and_far_rig()
    rng = np.random.RandomState(1)
    truth = rng.uniform(-0.5, 0.5, (20, 3)) + [0, 0, 1]
    joints = rig.project(truth) + rng.normal(0, 3.0, (20, 4, 2))
    conf = rng.uniform(0.4, 1.0, (20, 4))
    points = depth_weighted_dlt(rig, joints, conf, np.full((20, 4), 1e6), min_conf=0.3, outlier_fraction=1.0).points
    assert points.shape == truth.shape   # a point for each (the zip below would stop at the shorter)
    for point, seen, weight, start in zip(points, joints, conf, truth):
        best = least_squares(lambda x, seen=seen, weight=weight: ((rig.project(x) - seen) * weight[:, None]).ravel(),
                             start).x
        np.testing.assert_allclose(point, best, atol=2e-3)


def test_a_view_far_off_is_dropped():
    rig = CameraRig(ring_rig(4))
    truth = np.array([[0.2, -0.1, 1.2]])
    joints = rig.project(truth)
    joints[0, 2] += [150.0, 0.0]
    conf = np.full((1, 4), 0.9)
    sizes = np.full((1, 4), 200.0)
    kept = depth_weighted_dlt(rig, joints, conf, sizes, min_conf=0.3, outlier_fraction=0.1)
    np.testing.assert_allclose(kept.points, truth, atol=1e-9)
    assert kept.used.tolist() == [[True, True, False, True]]
    pulled = depth_weighted_dlt(rig, joints, conf, sizes, min_conf=0.3, outlier_fraction=1.0).points
    assert np.linalg.norm(pulled - truth) > 0.01


def test_greedy_association_groups_each_person_and_a_lone_false_positive_makes_none():
    cameras = ring_rig(4)
    rig = CameraRig(cameras)
    truth = walking_persons(3, 1, area_m=3.0)[0]
    rng = np.random.RandomState(0)
    order = [rng.permutation(3) for _ in cameras]
    persons = [observe(cam, truth[perm], noise_px=1.0, rng=rng) for cam, perm in zip(cameras, order)]
    # A false positive 1 m above person 0, on no other view's epipolar lines (one that is, a two-view ghost,
    # is the plain baseline's known weakness: the project's association must reject those, issue 12 item 4).
    ghost = observe(cameras[1], truth[:1] + [[0.0, 0.0, 1.0]], noise_px=1.0, rng=rng)
    persons[1] = persons[1]._replace(**{k: np.concatenate([getattr(persons[1], k), getattr(ghost, k)])
                                       for k in ("boxes", "scores", "ids", "joints", "conf", "cov")})
    groups = associate_greedy(rig, [0, 1, 2, 3], persons, BaselineParams())
    assert len(groups) == 3 and (groups >= 0).all() and not (groups[:, 1] == 3).any()
    for group in groups:
        assert len({int(order[v][p]) for v, p in enumerate(group)}) == 1
    points = baseline_frame(rig, dict(zip(rig.names, persons)), BaselineParams())
    assert len(points) == 3


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    cameras = ring_rig(4, size=(640, 480), focal_px=500.0)
    truth = walking_persons(2, 10, fps=10.0, area_m=2.0)
    rng = np.random.RandomState(3)
    model = NoiseModel(size_fraction=0.005, conf_slope=0.01, floor_px=0.5)
    keypoints = [noisy_keypoints(cam, truth, model, rng, conf_low=0.5) for cam in cameras]
    return write_recording(tmp_path_factory.mktemp("recording"), cameras, truth, keypoints, fps=10.0)


def edgepose(*args):
    return subprocess.run([sys.executable, "-m", "edgepose.cli", *args], capture_output=True, text=True, timeout=300)


def test_eval_shows_the_poses_beside_the_baseline_on_the_same_detections(recording, tmp_path):
    out = tmp_path / "poses.jsonl"
    calibration = str(recording / "calibration.toml")
    run = edgepose("replay", "--calibration", calibration, "--openpose", str(recording), "--layout", "coco17",
                   "--fps", "10", "--min-hits", "1", "--out", str(out))
    assert run.returncode == 0, run.stderr
    args = [str(out), "--sim-gt", str(recording / "gt.npz"), "--baseline", "--calibration", calibration,
            "--openpose", str(recording / "pose"), "--layout", "coco17"]
    done = edgepose("eval", *args, "--json")
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    baseline = result["baseline"]
    assert baseline["recall"] == 1.0 and baseline["false_positives_per_frame"] == 0.0
    assert 0.5 < baseline["mpjpe_mm"]["average"] < 40.0
    assert result["mpjpe_ratio_to_baseline"] == pytest.approx(result["mpjpe_mm"]["average"]
                                                              / baseline["mpjpe_mm"]["average"])
    assert result["identity_switches"] == 0 and result["nees_joints"] > 0
    table = edgepose("eval", *args)
    assert table.returncode == 0 and "baseline" in table.stdout and "ratio" in table.stdout
    refused = edgepose("eval", str(out), "--sim-gt", str(recording / "gt.npz"), "--baseline")
    assert refused.returncode == 2 and "--baseline needs --calibration" in refused.stderr


@needs_data
def test_eval_baseline_beside_poses_against_actors_gt(tmp_path):
    shelf = os.path.join(DATA, "shelf")
    calibration, pickle = os.path.join(shelf, "calibration_shelf.json"), os.path.join(shelf, "pred_shelf_maskrcnn_hrnet_coco.pkl")
    out = tmp_path / "shelf.jsonl"
    run = edgepose("replay", "--calibration", calibration, "--voxelpose-pickle", pickle, "--fps", "25", "--min-hits",
                   "1", "--out", str(out))
    assert run.returncode == 0, run.stderr
    done = edgepose("eval", str(out), "--actors-gt", os.path.join(shelf, "actorsGT.mat"), "--baseline", "--calibration",
                    calibration, "--voxelpose-pickle", pickle, "--json")
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    # The fixture's three frames are not actorsGT's (README): both score 0 on the same frames.
    assert result["baseline"]["frames"] == result["frames"] and result["baseline"]["pcp"]["average"] == 0.0
    assert "pcp_ratio_to_baseline" in result
