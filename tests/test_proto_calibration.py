"""Calibration loaders and writers: the Shelf/Campus fixtures, TOML / JSON / YAML round trips, bad files."""
import json
import os
import sys

import cv2
import numpy as np
import pytest
from edgepose.proto.calibration import CalibrationError, load_calibration, save_calibration
from edgepose.proto.camera import Camera, rodrigues_to_matrix
from helpers_geom import DATA, needs_data


def ground_truth_pairs(mat_path):
    """(3D joints (14, 3) in metres, camera index, 2D joints (14, 2) in px) for every annotated view."""
    scipy_io = pytest.importorskip("scipy.io", reason="the MATLAB fixture reader: pip install scipy (device extra)")
    mat = scipy_io.loadmat(mat_path)
    pairs = []
    for actor3d, actor2d in zip(mat["actor3D"][0], mat["actor2D"][0]):
        for frame in range(actor3d.shape[0]):
            joints3d = actor3d[frame][0]
            if joints3d.size == 0:
                continue
            for cam, joints2d in enumerate(actor2d[frame][0][0]):
                if joints2d.size:
                    pairs.append((joints3d, cam, joints2d))
    return pairs


@needs_data
# Shelf's 2D ground truth are projections (we measured 0.04 px at most); Campus' are annotations (2.7 px).
@pytest.mark.parametrize("dataset, count, size, max_px", [("shelf", 5, (1032, 776), 0.1),
                                                          ("campus", 3, (360, 288), 4.0)])
def test_shelf_campus_reprojects_ground_truth(dataset, count, size, max_px):
    cameras = load_calibration(os.path.join(DATA, dataset, f"calibration_{dataset}.json"))
    assert [c.name for c in cameras] == [str(i) for i in range(count)]
    assert all(c.size == size for c in cameras)
    pairs = ground_truth_pairs(os.path.join(DATA, dataset, "actorsGT.mat"))
    assert len(pairs) >= count
    for joints3d, cam, joints2d in pairs:
        error = np.linalg.norm(cameras[cam].project(joints3d) - joints2d, axis=-1)
        assert error.max() < max_px, (dataset, cam, error.max())
        assert cameras[cam].in_front(joints3d).all()


@needs_data
def test_shelf_camera_centres_in_metres():
    cameras = load_calibration(os.path.join(DATA, "shelf", "calibration_shelf.json"))
    with open(os.path.join(DATA, "shelf", "calibration_shelf.json")) as f:
        raw = json.load(f)
    assert [cam.name for cam in cameras] == sorted(raw) == [str(i) for i in range(5)]
    for cam in cameras:
        np.testing.assert_allclose(cam.center, np.array(raw[cam.name]["T"]).ravel() / 1000.0, atol=1e-9)


def random_cameras(rng, count=3):
    cameras = []
    for i in range(count):
        K = [[rng.uniform(500, 900), 0.0, 320.5], [0.0, rng.uniform(500, 900), 240.25], [0.0, 0.0, 1.0]]
        dist = rng.uniform(-0.1, 0.1, 5)
        cameras.append(Camera(f"cam_{i:02d}", (640, 480), K, dist, rodrigues_to_matrix(rng.uniform(-2, 2, 3)),
                              rng.uniform(-3, 3, 3)))
    return cameras


def assert_same_cameras(a, b, atol=1e-9):
    assert [c.name for c in a] == [c.name for c in b]
    for x, y in zip(a, b):
        assert x.size == y.size
        for key in ("K", "dist", "R", "t"):
            np.testing.assert_allclose(getattr(x, key), getattr(y, key), atol=atol, err_msg=key)


@pytest.mark.parametrize("ext", [".toml", ".json", ".yaml", ".yml"])
def test_round_trip(tmp_path, ext):
    cameras = random_cameras(np.random.RandomState(4))
    path = str(tmp_path / ("cal" + ext))
    save_calibration(path, cameras)
    assert_same_cameras(load_calibration(path), cameras)


@needs_data
def test_shelf_to_toml_round_trip(tmp_path):
    cameras = load_calibration(os.path.join(DATA, "shelf", "calibration_shelf.json"))
    save_calibration(str(tmp_path / "shelf.toml"), cameras)
    assert_same_cameras(load_calibration(str(tmp_path / "shelf.toml")), cameras, atol=1e-6)


ANIPOSE_TOML = """\
[cam_0]
name = "A"
size = [ 1920, 1080,]
matrix = [ [ 1500.0, 0.0, 959.5,], [ 0.0, 1490.0, 539.5,], [ 0.0, 0.0, 1.0,],]
distortions = [ -0.21, 0.05, 0.001, -0.002, 0.01,]
rotation = [ 0.3, -1.2, 0.4,]
translation = [ 120.0, -35.0, 2400.0,]

[cam_1]
name = "B"
size = [ 1920, 1080,]
matrix = [ [ 1400.0, 0.0, 960.0,], [ 0.0, 1400.0, 540.0,], [ 0.0, 0.0, 1.0,],]
distortions = [ 0.0, 0.0, 0.0, 0.0,]
rotation = [ 0.0, 0.0, 0.0,]
translation = [ 0.0, 0.0, 0.0,]
fisheye = false

[metadata]
adjusted = false
error = 0.0
"""


def test_aniposelib_toml_in_millimetres(tmp_path):
    path = tmp_path / "calibration.toml"
    path.write_text(ANIPOSE_TOML)
    a, b = load_calibration(str(path), translation_scale=0.001)
    assert (a.name, a.size, b.name) == ("A", (1920, 1080), "B")
    np.testing.assert_allclose(a.R, cv2.Rodrigues(np.array([0.3, -1.2, 0.4]))[0], atol=1e-12)
    np.testing.assert_allclose(a.t, [0.12, -0.035, 2.4])
    np.testing.assert_allclose(a.dist, [-0.21, 0.05, 0.001, -0.002, 0.01])
    np.testing.assert_allclose(b.dist, 0.0)  # four Pose2Sim-style coefficients, k3 = 0
    point = np.array([[0.1, 0.2, 0.3]])
    theirs, _ = cv2.projectPoints(point, np.array([0.3, -1.2, 0.4]), a.t, a.K, a.dist)
    np.testing.assert_allclose(a.project(point), theirs[:, 0], atol=1e-6)


def write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


GOOD = {"name": "left", "size": [640, 480], "K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]], "t": [0, 0, 1],
        "rvec": [0, 0, 0]}


@pytest.mark.parametrize("change, words", [
    ({"K": [[500, 0], [0, 500]]}, ["'left'", "'K'", "shape (3, 3)"]),
    ({"t": [0, 0, float("nan")]}, ["'left'", "'t'", "finite"]),
    ({"size": "big"}, ["'left'", "'size'"]),
    ({"dist": [0.1]}, ["'left'", "'dist'"]),
    ({"R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}, ["'left'", "exactly one of 'R'"]),
    ({"rvec": None}, ["'left'", "'rvec'"]),
    ({"K": [[-500, 0, 320], [0, 500, 240], [0, 0, 1]]}, ["'left'", "focal"]),
    ({"name": 7}, ["cameras[0]", "'name'"]),
])
def test_bad_json_names_file_camera_and_key(tmp_path, change, words):
    entry = dict(GOOD)
    entry.update(change)
    entry = {k: v for k, v in entry.items() if v is not None}
    path = write(tmp_path, "bad.json", json.dumps({"cameras": [entry]}))
    with pytest.raises(CalibrationError) as err:
        load_calibration(path)
    for word in [path] + words:
        assert word in str(err.value)


def test_missing_key_lists_present_keys(tmp_path):
    entry = {k: v for k, v in GOOD.items() if k != "t"}
    path = write(tmp_path, "bad.yaml", json.dumps({"cameras": [entry]}))
    with pytest.raises(CalibrationError, match=r"camera 'left': missing key 't' \(keys present"):
        load_calibration(path)


@pytest.mark.parametrize("name, text, words", [
    ("c.json", "{not json", "not valid JSON"),
    ("c.yaml", "cameras: [a: : b", "not valid YAML"),
    ("c.yaml", "just text", "list 'cameras'"),
    ("c.json", json.dumps({"cameras": []}), "no cameras found"),
    ("c.json", json.dumps({"cameras": [GOOD, GOOD]}), "unique"),
    ("c.toml", "[cam_0\nname = 1", "not valid TOML"),
    ("c.toml", ANIPOSE_TOML.replace("fisheye = false", "fisheye = true"), "fisheye"),
    ("c.toml", ANIPOSE_TOML.replace("rotation = [ 0.3, -1.2, 0.4,]", "rotation = 1"), "'cam_0': 'rotation'"),
    ("c.toml", ANIPOSE_TOML.replace("[cam_0]\n", "cam_0 = 3\n[cam_9]\n"), "top-level key 'cam_0'"),
    ("c.xml", "<x/>", "unknown calibration format '.xml'"),
    ("calibration_lab.json", json.dumps({"0": {"fx": 1}}), "no image size: name the file after its dataset "
                                                           "(shelf: 1032x776, campus: 360x288), or pass size=("),
    ("calibration_shelf.json", json.dumps({"0": {"fx": 1}}), "camera '0': missing key 'fy'"),
    ("calibration_shelf.json", json.dumps({"0": [1, 2]}), "camera '0' must be a mapping"),
    ("c.json", json.dumps({"cameras": [dict(GOOD, size=[640.5, 480])]}), "size must be positive integers"),
    ("c.toml", ANIPOSE_TOML.replace("size = [ 1920, 1080,]", "size = [ 1920, -1,]", 1), "camera 'A': size"),
    # numpy took true as 1 and "1920" as 1920 without a word
    ("c.toml", ANIPOSE_TOML.replace("0.0, 0.0, 0.0, 0.0,]", "true, false, true, false,]", 1),
     "camera 'cam_1': 'distortions' must be finite numbers of shape (4,) or (5,), got [True, False, True, False]"),
    ("c.json", json.dumps({"cameras": [dict(GOOD, size=["640", "480"])]}),
     "'size' must be finite numbers of shape (2,), got ['640', '480']"),
])
def test_bad_files(tmp_path, name, text, words):
    path = write(tmp_path, name, text)
    with pytest.raises(CalibrationError) as err:
        load_calibration(path)
    assert path in str(err.value) and words in str(err.value)


@needs_data
def test_bad_shelf_entry_names_camera_and_key(tmp_path):
    with open(os.path.join(DATA, "shelf", "calibration_shelf.json")) as f:
        raw = json.load(f)
    raw["3"]["R"] = [[1, 0], [0, 1]]
    path = write(tmp_path, "calibration_shelf.json", json.dumps(raw))
    with pytest.raises(CalibrationError, match=r"camera '3': 'R' must be finite numbers of shape \(3, 3\)"):
        load_calibration(path)
    del raw["3"]["R"]
    path = write(tmp_path, "my_rig.json", json.dumps(raw))
    with pytest.raises(CalibrationError, match="camera '3': missing key 'R'"):
        load_calibration(path, size=(1032, 776))


@needs_data
@pytest.mark.parametrize("R", [[[0, 0, 0]] * 3, [[2, 0, 0], [0, 2, 0], [0, 0, 2]], [[0, 1, 0], [1, 0, 0], [0, 0, 1]]])
def test_a_shelf_r_that_is_no_rounded_rotation_is_refused(tmp_path, R):
    """The nearest rotation (SVD) of zeros or of 2 I is I, of a reflection a rotation: such files loaded."""
    with open(os.path.join(DATA, "shelf", "calibration_shelf.json")) as f:
        raw = json.load(f)
    raw["2"]["R"] = R
    path = write(tmp_path, "calibration_shelf.json", json.dumps(raw))
    with pytest.raises(CalibrationError) as err:
        load_calibration(path)
    assert str(err.value) == (f"{path}: camera '2': 'R' must be a rotation (orthonormal, det +1) to 0.0001, "
                              f"got {R!r}")


def test_missing_file_and_unwritable_format(tmp_path):
    with pytest.raises(CalibrationError, match="no such calibration file"):
        load_calibration(str(tmp_path / "nope.toml"))
    with pytest.raises(CalibrationError, match="cannot write format '.txt'"):
        save_calibration(str(tmp_path / "x.txt"), random_cameras(np.random.RandomState(0), 1))


def test_toml_without_a_reader_says_what_to_install(tmp_path, monkeypatch):
    path = write(tmp_path, "calibration.toml", ANIPOSE_TOML)
    for name in ("tomllib", "tomli", "toml"):  # as on Python 3.7 without tomli
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(CalibrationError, match=r"needs Python 3.11 or the package tomli \(pip install tomli\)"):
        load_calibration(path)
    monkeypatch.undo()
    assert len(load_calibration(path)) == 2
