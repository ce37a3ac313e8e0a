"""Recordings on disk in the simulator's layout (DIR/calibration.toml, DIR/pose/<camera>_json/ OpenPose JSON in
COCO-17, DIR/gt.npz), with detection noise of a known `NoiseModel`, for the baseline and fit-noise tests."""
import json
from pathlib import Path

import numpy as np
from edgepose.backend.noise_model import NoiseModel, person_size_px
from edgepose.proto.calibration import save_calibration
from edgepose.proto.joints import BONES
from edgepose.sim.scene import Scene


def noisy_keypoints(camera, truth: np.ndarray, model: NoiseModel, rng: np.random.RandomState,
                    conf_low: float = 0.3) -> np.ndarray:
    """COCO-17 keypoints (T, P, 17, 3) of persons (T, P, 17, 3) in `camera`: confidence uniform in
    [conf_low, 1], pixel noise of sigma `model.sigma_px(conf, true person size)` per coordinate."""
    uv = camera.project(truth)
    conf = rng.uniform(conf_low, 1.0, truth.shape[:-1])
    size = person_size_px(uv, np.ones(truth.shape[:-1], dtype=bool))[..., None]
    uv = uv + rng.normal(0.0, 1.0, uv.shape) * model.sigma_px(conf, size)[..., None]
    return np.concatenate([uv, conf[..., None]], axis=-1)


def write_recording(folder: Path, cameras, truth: np.ndarray, keypoints, fps: float = 30.0) -> Path:
    """Write the layout; keypoints[c] (T, P, 17, 3) are camera c's detections. Returns `folder`."""
    folder.mkdir(parents=True, exist_ok=True)
    save_calibration(str(folder / "calibration.toml"), cameras)
    for cam, kp in zip(cameras, keypoints):
        sub = folder / "pose" / f"{cam.name}_json"
        sub.mkdir(parents=True)
        for t, persons in enumerate(kp):
            people = [{"person_id": [-1], "pose_keypoints_2d": p.ravel().tolist()} for p in persons]
            (sub / f"{cam.name}.{t:04d}.json").write_text(json.dumps({"version": 1.3, "people": people}))
    Scene(truth, np.zeros((truth.shape[1], len(BONES))), fps, (-5.0, -5.0, 5.0, 5.0), 0).save(str(folder / "gt.npz"))
    return folder
