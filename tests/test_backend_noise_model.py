"""The 2D noise model of detections without covariances, its config keys, and the OpenPose folder namings."""
import json
from pathlib import Path

import numpy as np
import pytest
from edgepose.backend.detections import DetectionsError, load_openpose, numbered_frames, persons_from_keypoints
from edgepose.backend.noise_model import NoiseModel, default_noise_model, noise_model_from_config, person_size_px
from edgepose.proto.config import ConfigError, parse_backend_config


def test_sigma_scales_with_size_and_falls_with_confidence_down_to_the_floor():
    model = NoiseModel(size_fraction=0.01, conf_slope=0.05, floor_px=2.0)
    sigma = model.sigma_px(np.array([1.0, 0.5, 1.0, 1.0]), np.array([400.0, 400.0, 800.0, 100.0]))
    np.testing.assert_allclose(sigma, [4.0, 400 * (0.01 + 0.025), 8.0, 2.0])
    np.testing.assert_allclose(model.cov(np.array([0.5]), np.array([400.0])), [[14.0 ** 2, 0.0, 14.0 ** 2]])


def test_person_size_is_the_larger_side_of_the_present_joints_box():
    joints = np.array([[[10.0, 20.0], [30.0, 120.0], [500.0, 500.0]], [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]])
    present = np.array([[True, True, False], [False, False, False]])
    np.testing.assert_allclose(person_size_px(joints, present), [100.0, 0.0])


def test_config_keys_have_defaults_and_are_checked():
    config = parse_backend_config("noise_model: {size_fraction: 0.02, conf_slope: 0.1, floor_px: 0.5}")
    assert noise_model_from_config(config) == NoiseModel(0.02, 0.1, 0.5)
    defaults = noise_model_from_config(parse_backend_config("{}"))
    assert defaults == default_noise_model() and defaults.floor_px > 0
    with pytest.raises(ConfigError, match="noise_model.floor_px"):
        parse_backend_config("noise_model: {floor_px: 0}")


def test_keypoints_get_the_noise_models_covariance_and_absent_joints_none():
    kp = np.zeros((1, 17, 3))
    kp[0, :, 0] = 100.0 + 10.0 * np.arange(17)        # 160 px wide
    kp[0, :, 1] = 50.0 + 20.0 * np.arange(17)         # 320 px tall: size 320
    kp[0, :, 2] = 0.8
    kp[0, 3, 2] = 0.0
    model = NoiseModel(size_fraction=0.01, conf_slope=0.1, floor_px=1.0)
    persons = persons_from_keypoints(kp, model)
    expected = (320.0 * (0.01 + 0.1 * 0.2)) ** 2
    np.testing.assert_allclose(persons.cov[0, 0], [expected, 0.0, expected])
    np.testing.assert_allclose(persons.cov[0, 3], 0.0)


def _write(folder: Path, names):
    folder.mkdir(parents=True, exist_ok=True)
    for i, name in enumerate(names):
        kp = np.zeros((17, 3))
        kp[:, :2] = 100.0 + i
        kp[:, 2] = 0.9
        kp[1, :2] += 50.0
        (folder / name).write_text(json.dumps({"people": [{"pose_keypoints_2d": kp.ravel().tolist()}]}))


@pytest.mark.parametrize("pattern", ["video_{:012d}_keypoints.json", "cam01.{:04d}.json"])
def test_both_namings_load_in_frame_number_order(tmp_path, pattern):
    # Written out of order, and across a digit-count change (9 -> 10), which sorting by name would misorder
    # for names without zero padding.
    numbers = [10, 8, 9, 11]
    for cam in ("cam1_json", "cam2_json"):
        folder = tmp_path / cam
        folder.mkdir()
        for n in numbers:
            kp = np.zeros((17, 3))
            kp[:, :2], kp[:, 2] = float(n), 0.9
            kp[0, :2] += 40.0
            (folder / pattern.format(n)).write_text(json.dumps({"people": [{"pose_keypoints_2d": kp.ravel().tolist()}]}))
    rec = load_openpose(str(tmp_path), "coco17", ["cam1", "cam2"])
    assert len(rec.frames) == 4
    assert [float(f["cam2"].joints[0, 1, 0]) for f in rec.frames] == [8.0, 9.0, 10.0, 11.0]


def test_unpadded_numbers_order_numerically(tmp_path):
    _write(tmp_path, [f"c.{n}.json" for n in (10, 8, 9)])
    assert [p.name for _, p in numbered_frames(tmp_path)] == ["c.8.json", "c.9.json", "c.10.json"]


def test_a_gap_is_an_error_naming_the_missing_frames(tmp_path):
    _write(tmp_path / "cam1_json", [f"cam01.{n:04d}.json" for n in (0, 1, 4)])
    with pytest.raises(DetectionsError, match=r"frames 2\.\.3 are missing.*cam01\.0001\.json and cam01\.0004\.json"):
        load_openpose(str(tmp_path), "coco17", ["cam1"])


def test_mixed_namings_and_duplicate_numbers_are_errors(tmp_path):
    _write(tmp_path / "mixed", ["cam01.0000.json", "video_000000000001_keypoints.json"])
    with pytest.raises(DetectionsError, match="mixed file namings"):
        numbered_frames(tmp_path / "mixed")
    _write(tmp_path / "twice", ["c.01.json", "c.1.json"])
    with pytest.raises(DetectionsError, match="frame 1 twice"):
        numbered_frames(tmp_path / "twice")
    _write(tmp_path / "none", ["keypoints.json"])
    with pytest.raises(DetectionsError, match="no frame number"):
        numbered_frames(tmp_path / "none")


def test_a_recording_folder_with_pose_is_accepted_and_a_short_camera_has_no_detections_after_its_end(tmp_path):
    _write(tmp_path / "pose" / "cam1_json", [f"cam1.{n:04d}.json" for n in range(3)])
    _write(tmp_path / "pose" / "cam2_json", [f"cam2.{n:04d}.json" for n in range(2)])
    rec = load_openpose(str(tmp_path), "coco17", ["cam1", "cam2"])
    assert len(rec.frames) == 3
    assert len(rec.frames[2]["cam1"].ids) == 1 and len(rec.frames[2]["cam2"].ids) == 0
