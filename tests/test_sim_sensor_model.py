"""Simulated pose net and detector, decoded by the device's real crop geometry and heatmap post-processing
(through edgepose.sim.sensor_bench)."""
import numpy as np
import pytest
from edgepose.backend.metrics import jdr
from edgepose.device.crops import crop_affine
from edgepose.proto.joints import JOINT_CLASSES
from edgepose.sim.rigs import make_rig
from edgepose.sim.scene import Scene, simulate
from edgepose.sim.sensor_bench import decode_ground_truth_crops, ground_truth_crops
from edgepose.sim.sensor_model import SimulatedPoseNet, observe

QUIET = dict(noise_m=0.0, noise_per_m=0.0, swap_rate=0.0, swap_close=1e-9)


@pytest.fixture(scope="module")
def single_h36m():
    return SimulatedPoseNet.from_rig("h36m", 0, seed=4, persons=1, seconds=20.0)


def test_heatmaps_have_the_pose_net_shape(single_h36m):
    view = single_h36m.view(0)
    heatmaps = single_h36m.heatmaps(ground_truth_crops(view.pixels[[0]]), 0)
    assert heatmaps.shape == (1, 64, 48, 17) and heatmaps.dtype == np.float32
    assert heatmaps.min() >= 0.0 and heatmaps.max() <= 1.0
    assert single_h36m.heatmaps(np.zeros((0, 2, 3)), 0).shape == (0, 64, 48, 17)


def test_unoccluded_joints_peak_at_the_ground_truth_and_occluded_ones_are_weaker():
    net = SimulatedPoseNet.from_rig("h36m", 1, seed=4, persons=1, seconds=20.0, **QUIET)
    d = decode_ground_truth_crops(net, frame_stride=6)
    error = np.linalg.norm(d["joints"] - d["gt"], axis=-1)
    heatmap_px = d["head"][:, None] / 5.0 * np.ones_like(error)  # about one heatmap pixel for these crops
    visible = ~d["occluded"] & (d["conf"] > 0)
    assert visible.mean() > 0.5
    assert np.median(error[visible] / heatmap_px[visible]) < 0.5
    assert np.mean(error[visible] < heatmap_px[visible]) > 0.95
    assert d["occluded"].mean() > 0.05
    assert d["conf"][d["occluded"]].mean() < d["conf"][~d["occluded"]].mean() - 0.15


def test_jdr_of_the_default_error_model_is_that_of_real_pose_nets(single_h36m):
    d = decode_ground_truth_crops(single_h36m)
    rates = jdr(d["joints"], d["gt"], d["head"], pred_valid=d["conf"] > 0)
    assert 0.85 <= rates["average"] <= 0.97, rates
    limbs = {k: v for k, v in rates.items() if k in JOINT_CLASSES}
    assert min(limbs, key=limbs.get) == "wrists", rates
    assert rates["ankles"] < rates["hips"] and rates["wrists"] < rates["shoulders"]


def test_noise_grows_with_distance():
    net = SimulatedPoseNet.from_rig("lab16", 0, seed=2, persons=6, seconds=10.0, misplace_self=0.0,
                                    misplace_other=0.0, swap_rate=0.0, swap_close=1e-9)
    metres, depths = [], []
    for frame in range(0, net.frames, 5):
        view = net.view(frame)
        pixels = net.observed_peaks(frame)[0]
        ok = view.in_image
        metres.append((np.linalg.norm(pixels - view.pixels, axis=-1) * view.depth / net.camera.K[0, 0])[ok])
        depths.append(view.depth[ok])
    metres, depths = np.concatenate(metres), np.concatenate(depths)
    near, far = metres[depths < np.percentile(depths, 25)], metres[depths > np.percentile(depths, 75)]
    assert far.mean() > 1.2 * near.mean()


def test_a_person_behind_another_is_occluded_by_depth_order():
    camera = make_rig("h36m").cameras[0]
    one = simulate((-2.0, -2.0, 2.0, 2.0), persons=1, seconds=0.1, seed=0).joints[0, 0]
    centre = one[:, :2].mean(axis=0)
    towards = camera.center[:2] - centre
    towards /= np.linalg.norm(towards)
    front = one + np.array([*(towards * 1.0), 0.0])
    behind = one - np.array([*(towards * 1.0), 0.0])
    view = observe(camera, np.stack([front, behind]))
    assert not view.occluded_other[0].any()
    assert view.occluded_other[1, [5, 6, 11, 12]].sum() >= 3  # the torso behind a torso
    alone = observe(camera, behind[None])
    assert not alone.occluded_other.any()


def test_same_inputs_same_outputs_in_any_order(single_h36m):
    rebuilt = SimulatedPoseNet.from_rig("h36m", 0, seed=4, persons=1, seconds=20.0)
    affines = ground_truth_crops(single_h36m.view(40).pixels[[0]])
    later = single_h36m.heatmaps(affines, 40)
    rebuilt.heatmaps(affines, 3)
    np.testing.assert_array_equal(rebuilt.heatmaps(affines, 40), later)
    np.testing.assert_array_equal(rebuilt.detect(40)[0], single_h36m.detect(40)[0])
    other_seed = SimulatedPoseNet.from_rig("h36m", 0, seed=5, persons=1, seconds=20.0)
    assert not np.array_equal(other_seed.scene.joints, rebuilt.scene.joints)


def test_detector_finds_the_persons_and_adds_false_ones():
    net = SimulatedPoseNet.from_rig("shelf", 2, seed=1, persons=3, seconds=10.0, false_person_rate=0.0)
    found, total = 0, 0
    for frame in range(0, net.frames, 10):
        view = net.view(frame)
        boxes, scores = net.detect(frame)
        assert boxes.shape == (len(scores), 4) and np.all((scores >= 0.5) & (scores <= 1.0))
        centres = (boxes[:, :2] + boxes[:, 2:]) / 2
        for p in np.flatnonzero(view.in_image.all(axis=1)):
            lo, hi = view.pixels[p].min(axis=0), view.pixels[p].max(axis=0)
            total += 1
            found += bool(np.any(np.all((centres > lo) & (centres < hi), axis=1)))
    assert total > 20 and found / total > 0.85
    noisy = SimulatedPoseNet.from_rig("shelf", 2, seed=1, persons=3, seconds=10.0, false_person_rate=1.0)
    extra = [len(noisy.detect(f)[1]) - len(net.detect(f)[1]) for f in range(0, net.frames, 10)]
    assert all(e == 1 for e in extra)


def test_a_crop_without_a_person_stays_below_the_validity_threshold(single_h36m):
    far_away = crop_affine(np.array([[-900.0, -900.0, -600.0, -500.0]]), (48, 64))
    assert single_h36m.heatmaps(far_away, 0).max() < 0.3


def test_bad_inputs_name_the_fix(single_h36m):
    with pytest.raises(ValueError, match=r"\(N, 2, 3\)"):
        single_h36m.heatmaps(np.zeros((2, 3)), 0)
    with pytest.raises(IndexError, match="simulate more seconds"):
        single_h36m.view(single_h36m.frames)
    with pytest.raises(ValueError, match="0..3"):
        SimulatedPoseNet.from_rig("h36m", 4, seed=0)


def test_builds_from_a_scene_directly():
    rig = make_rig("h36m")
    scene = simulate(rig.area, persons=2, seconds=1.0, seed=9)
    net = SimulatedPoseNet(rig.cameras[3], scene, camera_index=3, seed=9)
    assert isinstance(net.scene, Scene) and net.frames == 30
    assert net.view(29).pixels.shape == (2, 17, 2)
