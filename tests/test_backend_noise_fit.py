"""`edgepose fit-noise`: the restricted maximum-likelihood fit recovers the constants of simulated detections
with known noise, outliers and a camera offset; the CLI writes a config snippet the backend config reads."""
import json
import subprocess
import sys

import numpy as np
import pytest
from edgepose.backend.detections import Recording, persons_from_keypoints
from edgepose.backend.noise_fit import NoiseFitError, fit_noise
from edgepose.backend.noise_model import NoiseModel, noise_model_from_config
from edgepose.backend.synthetic import ring_rig, walking_persons
from edgepose.proto.config import load_backend_config
from helpers_recording import noisy_keypoints, write_recording

pytestmark = pytest.mark.long_file   # tests/conftest.py: its file starts first in the parallel run

TRUE = NoiseModel(size_fraction=0.004, conf_slope=0.02, floor_px=0.8)
START = NoiseModel(size_fraction=0.01, conf_slope=0.001, floor_px=2.0)


def _scene(seed=5, outliers=0.0, offset=(0.0, 0.0)):
    """6 cameras on a 6 m ring, 3 persons over a 5 m area (80 to 240 px tall): keypoints per camera; a share
    `outliers` of the joints 60 px off, camera 2 shifted by `offset` px."""
    cameras = ring_rig(6, radius_m=6.0)
    truth = walking_persons(3, 30, fps=10.0, area_m=5.0)
    rng = np.random.RandomState(seed)
    keypoints = [noisy_keypoints(cam, truth, TRUE, rng) for cam in cameras]
    for kp in keypoints:
        wrong = rng.uniform(size=kp.shape[:-1]) < outliers
        kp[wrong, :2] += 60.0 * np.array([np.cos(1.0), np.sin(1.0)])
    keypoints[2][..., :2] += offset
    return cameras, truth, keypoints


def _recording(cameras, keypoints):
    return Recording([{cam.name: persons_from_keypoints(kp[t]) for cam, kp in zip(cameras, keypoints)}
                      for t in range(len(keypoints[0]))], {})


def _close(fitted, true=TRUE, rel=0.1):
    for key, value in true._asdict().items():
        assert fitted[key] == pytest.approx(value, rel=rel), key


def test_the_fit_recovers_known_constants_despite_outliers():
    cameras, _, keypoints = _scene(outliers=0.01)
    result = fit_noise(cameras, _recording(cameras, keypoints), START)
    _close(result["noise_model"])
    assert result["floor_fitted"] and 0.005 < result["outlier_share"] < 0.03
    rows = result["by_confidence"]
    assert rows[0]["sigma_px"] > rows[-1]["sigma_px"]            # low confidence, larger error
    for row in rows + result["by_size"]:
        assert row["sigma_px"] == pytest.approx(row["model_sigma_px"], rel=0.15)


def test_a_camera_offset_is_reported_and_removed_with_camera_bias():
    cameras, _, keypoints = _scene(offset=(6.0, -4.0))
    recording = _recording(cameras, keypoints)
    plain = fit_noise(cameras, recording, START)
    assert plain["noise_model"]["size_fraction"] > 1.3 * TRUE.size_fraction   # the offset taken as noise
    biased = plain["by_camera"][2]["mean_residual_px"]
    assert biased[0] > 3.0 and biased[1] < -2.0
    corrected = fit_noise(cameras, recording, START, camera_bias=True)
    _close(corrected["noise_model"])
    # Moving the 3D points absorbs part of an offset (spread over all cameras), so only its direction is known:
    # camera 2's stands out along the applied one, and no camera keeps a mean residual.
    offsets = np.array(list(corrected["camera_bias_px"].values()))
    excess = offsets[2] - np.delete(offsets, 2, axis=0).mean(0)
    assert excess.dot([6.0, -4.0]) / np.linalg.norm(excess) / np.hypot(6.0, 4.0) > 0.9
    assert max(np.abs(row["mean_residual_px"]).max() for row in corrected["by_camera"]) < 0.3


def edgepose(*args):
    return subprocess.run([sys.executable, "-m", "edgepose.cli", *args], capture_output=True, text=True, timeout=300)


def test_fit_noise_command_writes_a_snippet_the_config_reads(tmp_path):
    cameras, truth, keypoints = _scene(seed=7)
    folder = write_recording(tmp_path / "rec", cameras, truth, keypoints)
    snippet = tmp_path / "noise.yaml"
    done = edgepose("fit-noise", "--calibration", str(folder / "calibration.toml"), "--openpose", str(folder),
                    "--layout", "coco17", "--json", "--out", str(snippet))
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    _close(result["noise_model"])
    assert noise_model_from_config(load_backend_config(str(snippet))) == NoiseModel(
        *(float(f"{v:.6g}") for v in result["noise_model"].values()))
    table = edgepose("fit-noise", "--calibration", str(folder / "calibration.toml"), "--openpose", str(folder),
                     "--layout", "coco17")
    assert table.returncode == 0 and "noise_model:" in table.stdout and "camera cam3" in table.stdout


def test_two_cameras_cannot_constrain_the_fit():
    cameras, _, keypoints = _scene()
    with pytest.raises(NoiseFitError, match="3 or more consistent views"):
        fit_noise(cameras[:2], _recording(cameras[:2], keypoints[:2]), START)
