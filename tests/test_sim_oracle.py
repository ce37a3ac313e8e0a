"""The simulator's error truth and the oracle estimators on it (``sim.oracle``, ``tools/oracle-floor.py``)."""
import numpy as np
import pytest
from edgepose.proto.joints import BONES, JOINT_INDEX
from edgepose.sim.detection_model import DetectionErrors, simulate_camera_with_truth, simulate_detections
from edgepose.sim.oracle import _bone_matrix, best_causal_filter, truth_views, with_true_bones, wls_points
from edgepose.sim.rigs import make_rig
from edgepose.sim.scene import simulate


@pytest.fixture(scope="module")
def shelf():
    rig = make_rig("shelf")
    return rig, simulate(rig.area, persons=2, seconds=3.0, fps=15.0, seed=4)


def test_error_truth_describes_the_detections(shelf):
    rig, scene = shelf
    errors = DetectionErrors(swap_rate=0.05)
    plain = simulate_detections(rig.cameras, scene, errors, seed=4)
    normalised, outlier_errors, swapped_gap = [], [], []
    for c, camera in enumerate(rig.cameras):
        detections, truth = simulate_camera_with_truth(camera, scene, errors, 4, c)
        assert np.array_equal(detections.keypoints, plain[c].keypoints)
        t, slot = np.nonzero(detections.reported & (detections.truth >= 0))
        p = detections.truth[t, slot]
        kp = detections.keypoints[t, slot]
        seen = kp[..., 2] > 0
        error = kp[..., :2] - truth.pixels[t, p]
        sigma = truth.sigma_px[t, p]
        normal = seen & ~truth.outlier[t, p]
        normalised.append((error / sigma[..., None])[normal])
        outlier_errors.append(np.linalg.norm(error, axis=-1)[seen & truth.outlier[t, p]] / sigma[seen & truth.outlier[t, p]])
        # A swapped joint sits where its mirror joint is.
        mirror = truth.pixels[t, p][:, [JOINT_INDEX["right_knee"]]]
        swapped = seen[:, JOINT_INDEX["left_knee"]] & truth.swapped[t, p][:, JOINT_INDEX["left_knee"]] \
            & ~truth.gross[t, p][:, JOINT_INDEX["left_knee"]]
        swapped_gap.append(np.linalg.norm(kp[swapped, JOINT_INDEX["left_knee"], :2] - mirror[swapped, 0], axis=-1)
                           / sigma[swapped, JOINT_INDEX["left_knee"]])
    normalised = np.concatenate(normalised)
    assert np.std(normalised) == pytest.approx(1.0, abs=0.25)
    assert np.median(np.concatenate(outlier_errors)) > 3.0
    gaps = np.concatenate(swapped_gap)
    assert len(gaps) > 10 and np.median(gaps) < 3.0


def test_clean_detections_give_the_truth(shelf):
    rig, scene = shelf
    views = truth_views(rig.cameras, scene, DetectionErrors.clean(), seed=4)
    points, cov, valid = wls_points(rig.cameras, views.uv, views.conf, views.sigma_px)
    assert valid.mean() > 0.9
    assert np.abs(points - scene.joints)[valid].max() < 1e-6
    full = np.where(valid[..., None], cov, [1e-4, 0, 0, 1e-4, 0, 1e-4])
    fitted = with_true_bones(np.where(valid[..., None], points, scene.joints), full, scene.joints)
    assert np.abs(fitted - scene.joints).max() < 1e-5


def test_truth_lowers_the_error_step_by_step(shelf):
    rig, scene = shelf
    views = truth_views(rig.cameras, scene, DetectionErrors(), seed=4)
    all_views = wls_points(rig.cameras, views.uv, views.conf, views.sigma_px)
    inliers = wls_points(rig.cameras, views.uv, np.where(views.outlier, 0.0, views.conf), views.sigma_px)
    both = all_views[2] & inliers[2]

    def mpjpe(points):
        return np.linalg.norm(points - scene.joints, axis=-1)[both].mean()

    assert mpjpe(inliers[0]) < 0.9 * mpjpe(all_views[0])
    points = np.where(both[..., None], inliers[0], scene.joints)
    cov = np.where(both[..., None], inliers[1], [1e-4, 0, 0, 1e-4, 0, 1e-4])
    fitted = with_true_bones(points, cov, scene.joints)
    assert mpjpe(fitted) < mpjpe(inliers[0])
    lengths = np.linalg.norm(np.einsum("bj,tpjk->tpbk", _bone_matrix(), fitted), axis=-1)
    true = np.linalg.norm(np.einsum("bj,tpjk->tpbk", _bone_matrix(), scene.joints), axis=-1)
    assert len(BONES) == lengths.shape[-1]
    assert np.mean(np.abs(lengths - true) < 2e-3) > 0.97   # a soft constraint: a tight point may hold a bone off


def test_best_causal_filter_averages_white_noise_and_keeps_exact_estimates():
    rng = np.random.RandomState(0)
    t = np.arange(600) / 30.0
    truth = 0.1 * np.stack([np.sin(0.3 * t), np.cos(0.2 * t)], axis=-1)[:, None].repeat(20, axis=1)  # slow
    noisy = truth + 0.01 * rng.standard_normal(truth.shape)
    filtered = best_causal_filter(noisy, truth, lags=10)
    assert np.isnan(filtered[:10]).all()
    assert np.abs(filtered[10:] - truth[10:]).mean() < 0.5 * np.abs(noisy[10:] - truth[10:]).mean()
    assert np.allclose(best_causal_filter(truth, truth, lags=10)[10:], truth[10:])
