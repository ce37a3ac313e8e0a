"""`edgepose fit-cov`: the covariance scale from leave-one-out multi-view residuals. Recovery of a known scale
and known camera offsets from noise drawn with the published covariances, and the command on real video."""
import json
import subprocess
import sys

import numpy as np
import pytest
from edgepose.backend.cov_fit import collect, fit_cov_scale, leave_one_out, shifted_cameras
from edgepose.backend.detections import Recording
from edgepose.proto.calibration import load_calibration
from edgepose.proto.camera import Camera
from edgepose.proto.wire import Persons2D
from test_backend_video_replay import CALIBRATION, FRAMES, cut_clips, edgepose

# A standing person (COCO-17, metres, z up): head, arms hanging, legs.
TEMPLATE = np.array([
    [0.00, 0.08, 1.62], [0.03, 0.06, 1.65], [-0.03, 0.06, 1.65], [0.07, 0.0, 1.63], [-0.07, 0.0, 1.63],
    [0.18, 0.0, 1.42], [-0.18, 0.0, 1.42], [0.22, 0.02, 1.13], [-0.22, 0.02, 1.13], [0.24, 0.06, 0.88],
    [-0.24, 0.06, 0.88], [0.11, 0.0, 0.95], [-0.11, 0.0, 0.95], [0.12, 0.02, 0.52], [-0.12, 0.02, 0.52],
    [0.12, -0.02, 0.08], [-0.12, -0.02, 0.08]])


@pytest.fixture(scope="module")
def clips3(tmp_path_factory):
    """The first FRAMES frames of three Pose2Sim cameras (a joint needs three views here)."""
    return cut_clips(tmp_path_factory.mktemp("videos3"), ("cam01", "cam02", "cam03"))


def ring(count=4, radius=4.0, height=1.2):
    """Cameras on a circle looking at the origin's vertical axis (1000 x 1000 px, f = 1000 px)."""
    cameras = []
    for i, angle in enumerate(np.linspace(0, 2 * np.pi, count, endpoint=False)):
        centre = np.array([radius * np.cos(angle), radius * np.sin(angle), height])
        forward = np.array([0.0, 0.0, 0.9]) - centre
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        R = np.stack([right, np.cross(forward, right), forward])
        K = np.array([[1000.0, 0, 500], [0, 1000.0, 500], [0, 0, 1]])
        cameras.append(Camera(f"cam{i}", (1000, 1000), K, None, R, -R @ centre))
    return cameras


def recording(cameras, scale, offsets, frames=120, seed=0):
    """One person walking about, seen by every camera; each view's published covariance random (1.5 to 5 px,
    turned), its noise drawn with `scale` times it, plus the camera's offset (C, 2) px."""
    rng = np.random.RandomState(seed)
    sets = []
    for _ in range(frames):
        points = TEMPLATE + np.r_[rng.uniform(-0.8, 0.8, 2), 0.0] + rng.normal(0, 0.02, TEMPLATE.shape)
        frame = {}
        for c, camera in enumerate(cameras):
            sigma = rng.uniform(1.5, 5.0, (17, 2))
            turn = rng.uniform(0, np.pi, 17)
            rot = np.stack([np.stack([np.cos(turn), -np.sin(turn)], -1), np.stack([np.sin(turn), np.cos(turn)], -1)], -2)
            cov = rot @ (sigma[..., None] ** 2 * np.eye(2)) @ np.swapaxes(rot, -1, -2)
            noise = (rot @ (sigma * rng.normal(size=(17, 2)))[..., None])[..., 0] * np.sqrt(scale)
            pixels = camera.project(points) + noise + offsets[c]
            flat = np.stack([cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]], -1)
            box = np.r_[pixels.min(0), pixels.max(0)]
            frame[camera.name] = Persons2D(box[None], np.ones(1), np.zeros(1, np.int64), pixels[None],
                                           np.full((1, 17), 0.9), flat[None])
        sets.append(frame)
    return Recording(sets, {c.name: c.name for c in cameras})


def test_a_known_covariance_scale_is_recovered_overall_and_per_joint():
    cameras = ring()
    result = fit_cov_scale(cameras, recording(cameras, 0.3, np.zeros((4, 2))), sensor_cov_scale=2.0)
    assert result["scale"] == pytest.approx(0.3, rel=0.08)
    assert result["robust_scale"] == pytest.approx(0.3, rel=0.12)
    assert result["cov_scale"] == pytest.approx(0.6, rel=0.08)  # the sensors' scale times the factor
    for row in result["by_joint"].values():
        assert row["scale"] == pytest.approx(0.3, rel=0.3)
    assert result["outlier_share"] < 0.01


def test_camera_offsets_are_found_and_taken_out_or_counted_as_error():
    cameras = ring()
    offsets = np.array([[8.0, 0.0], [-5.0, 6.0], [0.0, -8.0], [-3.0, 2.0]])  # mean 0: offsets are relative
    data = recording(cameras, 0.3, offsets)
    removed = fit_cov_scale(cameras, data, 1.0, camera_bias=True)
    found = np.array([removed["camera_bias_px"][c.name] for c in cameras])
    np.testing.assert_allclose(found, offsets, atol=1.0)
    assert removed["scale"] == pytest.approx(0.3, rel=0.12)
    kept = fit_cov_scale(cameras, data, 1.0)
    assert kept["scale"] > 2 * removed["scale"]   # the offsets are part of the residuals then
    # The cameras with their principal points moved by the offsets explain the views without them.
    moved = shifted_cameras(cameras, removed["camera_bias_px"])
    assert fit_cov_scale(moved, data, 1.0)["scale"] == pytest.approx(0.3, rel=0.12)


def test_leave_one_out_residuals_are_zero_for_exact_views_and_need_two_other_views():
    cameras = ring()
    res = collect(cameras, recording(cameras, 0.0, np.zeros((4, 2)), frames=3))
    error, m, _ = leave_one_out(res, res.used, np.zeros((4, 2)))
    assert np.nanmax(np.abs(error)) < 0.05 and np.nanmax(m) < 1e-3
    two = res.used.copy()
    two[:, 2:] = False   # two views: no view has two others
    assert np.isnan(leave_one_out(res, two, np.zeros((4, 2)))[1]).all()


def test_shifted_cameras_move_every_projection_by_the_offset():
    cameras = ring()
    moved = shifted_cameras(cameras, {cameras[0].name: (4.0, -2.5)})
    points = TEMPLATE + [0.0, 0.0, 0.0]
    np.testing.assert_allclose(moved[0].project(points) - cameras[0].project(points), [[4.0, -2.5]] * 17, atol=1e-9)
    np.testing.assert_array_equal(moved[1].K, cameras[1].K)


def test_fit_cov_on_real_video_writes_the_shifted_calibration(tmp_path, clips3):
    out = tmp_path / "refined.toml"
    done = edgepose("fit-cov", "--videos", clips3, "--calibration", CALIBRATION, "--camera-bias",
                    "--calibration-out", str(out), "--json")
    result = json.loads(done.stdout)
    assert result["views"] > 3 * FRAMES and 0 < result["scale"] < 100 and np.isfinite(result["robust_scale"])
    assert "wrote %s" % out in done.stderr   # said on stderr: stdout stays the JSON
    offsets = result["camera_bias_px"]
    assert sorted(offsets) == ["cam_01", "cam_02", "cam_03"]   # each camera with a clip, by its calibration name
    refined = {c.name: c for c in load_calibration(str(out))}
    for camera in load_calibration(CALIBRATION):
        np.testing.assert_allclose(refined[camera.name].K[:2, 2] - camera.K[:2, 2],
                                   offsets.get(camera.name, (0.0, 0.0)), atol=1e-6)


def test_calibration_out_needs_camera_bias(tmp_path):
    done = failing_edgepose("fit-cov", "--videos", str(tmp_path), "--calibration", CALIBRATION,
                          "--calibration-out", str(tmp_path / "x.toml"))
    assert "--camera-bias" in done.stderr


def failing_edgepose(*args):
    done = subprocess.run([sys.executable, "-m", "edgepose.cli"] + list(args), capture_output=True, text=True,
                          timeout=120)
    assert done.returncode != 0
    return done
