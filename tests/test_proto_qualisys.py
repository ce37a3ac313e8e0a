"""Qualisys .qca.txt calibrations (edgepose.proto.qualisys) and cameras of re-encoded videos (fitted_to_frame)."""
import os

import cv2
import numpy as np
import pytest
from edgepose.proto.calibration import CalibrationError, fitted_to_frame, load_calibration
from edgepose.proto.camera import Camera, rodrigues_to_matrix
from edgepose.proto.qualisys import QualisysError, load_qca

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CALIBRATION = os.path.join(ROOT, ".cache", "pose2sim", "calibration")


def pose2sim_file(name: str) -> str:
    path = os.path.join(CALIBRATION, name)
    if not os.path.isfile(path):
        pytest.skip(f"{path} is missing: run `tools/fetch-pose2sim-demo.sh`")
    return path


def qca_camera(serial: str, model: str = "none", fov=(0, 0, 1087, 1919), intrinsic=None, transform=None) -> str:
    left, top, right, bottom = fov
    intrinsic = dict(dict(focalLengthU=107520.0, focalLengthV=107456.0, centerPointU=35200.0, centerPointV=62080.0,
                          radialDistortion1=-0.05, radialDistortion2=0.14, tangentalDistortion1=0.001,
                          tangentalDistortion2=-0.002), **(intrinsic or {}))
    rows = rodrigues_to_matrix([0.3, -1.2, 0.4])
    transform = dict({f"r{i + 1}{j + 1}": rows[i, j] for i in range(3) for j in range(3)},
                     **dict(dict(x=1500.0, y=-2000.0, z=1800.0), **(transform or {})))
    attributes = lambda values: " ".join(f'{k}="{v}"' for k, v in values.items())  # noqa: E731
    return (f'<camera active="1" model="{model}" serial="{serial}">'
            f'<fov_video left="{left}" top="{top}" right="{right}" bottom="{bottom}"/>'
            f"<transform {attributes(transform)}/><intrinsic {attributes(intrinsic)}/></camera>")


def write_qca(tmp_path, *cameras: str) -> str:
    path = tmp_path / "Calib.qca.txt"
    path.write_text("<?xml version='1.0' encoding='ASCII'?><calibration><cameras>" + "".join(cameras)
                    + "</cameras></calibration>")
    return str(path)


def test_pose2sim_demo_converts_like_pose2sim_but_for_the_distortion():
    """The demo's Calib.qca.txt against Pose2Sim's own conversion of it (Calib_qualisys.toml, from its wheel):
    the same cameras, sizes, intrinsics and extrinsics; the distortion 64 times Pose2Sim's (module docstring)."""
    ours = load_calibration(pose2sim_file("Calib.qca.txt"))
    theirs = load_calibration(pose2sim_file("Calib_qualisys.toml"))
    assert [c.name for c in ours] == [c.name for c in theirs] == ["cam_01", "cam_02", "cam_03", "cam_04"]
    for a, b in zip(ours, theirs):
        assert a.size == b.size == (1088, 1920)
        np.testing.assert_allclose(a.K, b.K, rtol=1e-12)
        np.testing.assert_allclose(a.R, b.R, atol=1e-12)
        np.testing.assert_allclose(a.t, b.t, atol=1e-12)
        np.testing.assert_allclose(a.dist[:4], 64 * b.dist[:4], rtol=1e-9)


def test_a_point_projects_where_the_qualisys_camera_looks(tmp_path):
    """A point on the camera's optical axis (Qualisys looks along its -z, the third row) lands on the principal
    point minus the field of view's corner; a point above it (Qualisys +y, the second row) lands above it."""
    path = write_qca(tmp_path, qca_camera("cam_1", fov=(16, 8, 1103, 1927)))
    camera, = load_qca(path)
    rows = rodrigues_to_matrix([0.3, -1.2, 0.4])
    position = np.array([1.5, -2.0, 1.8])
    centre = camera.project(position - 3.0 * rows[2])
    np.testing.assert_allclose(centre, [35200.0 / 64 - 16, 62080.0 / 64 - 8], atol=1e-9)
    above = camera.project(position - 3.0 * rows[2] + 0.5 * rows[1])
    assert above[1] < centre[1] - 100 and abs(above[0] - centre[0]) < 5
    assert camera.size == (1088, 1920)
    np.testing.assert_allclose(camera.dist, [-0.05, 0.14, 0.001, -0.002, 0.0])


def test_video_cameras_only_in_natural_order(tmp_path):
    path = write_qca(tmp_path, qca_camera("cam_10"), qca_camera("marker", model="Miqus M3"), qca_camera("cam_2"))
    assert [c.name for c in load_qca(path)] == ["cam_2", "cam_10"]


@pytest.mark.parametrize("cameras, message", [
    ([qca_camera("cam_1", intrinsic={"focalLengthU": "wide"})], "'cam_1': <intrinsic focalLengthU=...> must be"),
    ([qca_camera("cam_1", transform={"z": "nan"})], "<transform z=...> must be finite"),
    ([qca_camera("cam_1", model="Oqus")], "no video camera"),
    ([qca_camera("cam_1"), qca_camera("cam_1")], "its own non-empty serial"),
])
def test_bad_files_name_the_camera_and_attribute(tmp_path, cameras, message):
    with pytest.raises(QualisysError, match=message.replace("(", r"\(").replace("[", r"\[")):
        load_calibration(write_qca(tmp_path, *cameras))


def test_not_xml(tmp_path):
    path = tmp_path / "broken.qca.txt"
    path.write_text("<calibration><cameras>")
    with pytest.raises(CalibrationError, match="not valid XML"):
        load_calibration(str(path))


def test_fitted_camera_finds_a_dot_in_the_reencoded_image():
    """Dots drawn at projected places in a 1088 x 1920 image, the image scaled to 1080 wide by OpenCV and padded
    top and bottom to 1920 (a re-encode to 1080 x 1920): each dot's centroid is where the fitted camera
    projects the same point, to a small fraction of a pixel."""
    camera = Camera("cam", (1088, 1920), [[1680.0, 0, 533.0], [0, 1680.0, 948.0], [0, 0, 1]],
                    [-0.05, 0.14, 0.0, 0.0, 0.0], np.eye(3), [0.0, 0.0, 3.0])
    points = np.array([[x, y, 0.0] for x in (-0.7, 0.0, 0.8) for y in (-1.4, 0.2, 1.5)])
    image = np.zeros((1920, 1088), np.float32)
    yy, xx = np.mgrid[0:1920, 0:1088]
    for u, v in camera.project(points):
        image += np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 4.0 ** 2))
    scaled = cv2.resize(image, (1080, int(round(1920 * 1080 / 1088))), interpolation=cv2.INTER_LINEAR)
    pad = (1920 - scaled.shape[0]) // 2
    video = cv2.copyMakeBorder(scaled, pad, 1920 - scaled.shape[0] - pad, 0, 0, cv2.BORDER_CONSTANT, value=0)
    fitted = fitted_to_frame(camera, (1080, 1920))
    assert fitted.size == (1080, 1920)
    yy, xx = np.mgrid[0:1920, 0:1080]
    for u, v in fitted.project(points):
        window = (np.abs(xx - u) < 20) & (np.abs(yy - v) < 20)
        weights = video * window
        centroid = np.array([(weights * xx).sum(), (weights * yy).sum()]) / weights.sum()
        np.testing.assert_allclose(centroid, [u, v], atol=0.1)
    np.testing.assert_allclose(fitted.R, camera.R)
    np.testing.assert_allclose(fitted.dist, camera.dist)
