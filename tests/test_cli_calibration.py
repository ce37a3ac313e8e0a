"""`edgepose calibration convert` on the Pose2Sim demo's own Qualisys file and videos, and `eval-video
--reference-size`'s move of the reference into re-encoded videos' pixels."""
import os
import subprocess
import sys

import numpy as np
import pytest
from edgepose.backend import video_eval
from edgepose.proto.calibration import fitted_pixels, load_calibration

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
POSE2SIM = os.path.join(ROOT, ".cache", "pose2sim")
QCA = os.path.join(POSE2SIM, "calibration", "Calib.qca.txt")


def demo() -> str:
    if not (os.path.isfile(QCA) and os.path.isfile(os.path.join(POSE2SIM, "videos", "cam04.mp4"))):
        pytest.skip(f"the Pose2Sim demo (with Calib.qca.txt) is not in {POSE2SIM}: run `tools/fetch-pose2sim-demo.sh`")
    return POSE2SIM


def edgepose(*args):
    return subprocess.run([sys.executable, "-m", "edgepose.cli", "--log-level", "WARNING"] + list(args),
                          capture_output=True, text=True, timeout=300)


def test_convert_fits_each_camera_to_its_video(tmp_path):
    out = tmp_path / "videos.toml"
    done = edgepose("calibration", "convert", QCA, str(out), "--videos", os.path.join(demo(), "videos"))
    assert done.returncode == 0, done.stderr
    given = {c.name: c for c in load_calibration(QCA)}
    fitted = {c.name: c for c in load_calibration(str(out))}
    assert sorted(fitted) == sorted(given)
    for name in ("cam_01", "cam_02"):   # the videos re-encoded to 1080 wide
        assert fitted[name].size == (1080, 1920) and given[name].size == (1088, 1920)
        np.testing.assert_allclose(fitted[name].K[:2, :2], given[name].K[:2, :2] * 1080 / 1088, rtol=1e-12)
        point = np.array([0.3, 0.2, 1.0])   # a world point: lands where the re-encode moved its pixel
        np.testing.assert_allclose(fitted[name].project(point),
                                   fitted_pixels(given[name].project(point), (1088, 1920), (1080, 1920)), atol=1e-6)
    for name in ("cam_03", "cam_04"):   # as recorded
        assert fitted[name].size == given[name].size
        np.testing.assert_allclose(fitted[name].K, given[name].K, rtol=1e-12)
        np.testing.assert_allclose(fitted[name].R, given[name].R, atol=1e-12)


def test_convert_names_a_bad_input(tmp_path):
    done = edgepose("calibration", "convert", str(tmp_path / "missing.qca.txt"), str(tmp_path / "out.toml"))
    assert done.returncode != 0 and "no such calibration file" in done.stderr


def test_reference_moves_into_the_reencoded_videos_only():
    reference = video_eval.load_reference(os.path.join(demo(), "pose"), ["cam_01", "cam_02", "cam_03", "cam_04"])
    sizes = {"cam_01": (1080, 1920), "cam_02": (1080, 1920), "cam_03": (1088, 1920), "cam_04": (1088, 1920)}
    moved = video_eval.in_video_pixels(reference, (1088, 1920), sizes)
    assert sorted(moved) == sorted(reference) == sorted(sizes)   # every camera checked below, none left out
    for name, by_frame in reference.items():
        for k in (0, 57):
            before, after = by_frame[k], moved[name][k]
            assert np.array_equal(after[..., 2], before[..., 2])
            shift = np.abs(after[..., :2] - before[..., :2]).max()
            assert (shift > 3.0) if sizes[name][0] == 1080 else (shift < 1e-9)


def test_eval_video_names_a_bad_reference_size(tmp_path):
    done = edgepose("eval-video", "--videos", os.path.join(demo(), "videos"), "--calibration", QCA,
                    "--reference", os.path.join(demo(), "pose"), "--reference-size", "1088by1920")
    assert done.returncode != 0 and "--reference-size '1088by1920'" in done.stderr


def test_size_warnings_name_the_fix_and_stop_once_fitted():
    from edgepose.backend.video_replay import find_videos, size_warnings
    from edgepose.proto.calibration import fitted_to_frame
    videos_dir = os.path.join(demo(), "videos")  # skips first when the recording is not fetched
    cameras = load_calibration(QCA)
    videos = find_videos(videos_dir, [c.name for c in cameras])
    warnings = size_warnings(videos, {c.name: c.size for c in cameras})
    assert [w.split(":")[0] for w in warnings] == ["camera cam_01", "camera cam_02"]
    assert all("edgepose calibration convert" in w for w in warnings)
    fitted = [fitted_to_frame(c, videos[c.name].size) for c in cameras]
    assert size_warnings(videos, {c.name: c.size for c in fitted}) == []


@pytest.mark.parametrize("camera", ["cam_01", "cam_03"])
def test_the_videos_are_the_calibrated_images_as_fitted(camera):
    """Frame 0 of a video registered (SIFT, RANSAC affine on the static scene) against the session's extrinsics
    image of the same camera (1088 x 1920, the calibration's images) is the map `fitted_pixels` says: cam01's
    video (1080 wide) the image scaled and padded, not cropped; cam03's (1088) the identity."""
    cv2 = pytest.importorskip("cv2", reason="the registration needs OpenCV: pip install -e '.[backend]'")
    index = camera[-2:]
    still = os.path.join(demo(), "calibration", "extrinsics", f"cam{index}_ext.png")
    if not os.path.isfile(still):
        pytest.skip(f"{still} is missing: run `tools/fetch-pose2sim-demo.sh`")
    image = cv2.imread(still, cv2.IMREAD_GRAYSCALE)
    capture = cv2.VideoCapture(os.path.join(demo(), "videos", f"cam{index}.mp4"))
    ok, frame = capture.read()
    capture.release()
    assert ok and image.shape == (1920, 1088)
    frame = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    sift = cv2.SIFT_create(4000)
    (k1, d1), (k2, d2) = sift.detectAndCompute(image, None), sift.detectAndCompute(frame, None)
    pairs = [m for m, n in cv2.BFMatcher().knnMatch(d1, d2, k=2) if m.distance < 0.7 * n.distance]
    source = np.float32([k1[m.queryIdx].pt for m in pairs])
    target = np.float32([k2[m.trainIdx].pt for m in pairs])
    affine, inliers = cv2.estimateAffine2D(source, target, ransacReprojThreshold=1.5, maxIters=20000)
    assert inliers.sum() > 100
    corners = np.array([[100.0, 200.0], [990.0, 200.0], [100.0, 1700.0], [990.0, 1700.0]])
    registered = corners @ affine[:, :2].T + affine[:, 2]
    expected = fitted_pixels(corners, (1088, 1920), (frame.shape[1], frame.shape[0]))
    np.testing.assert_allclose(registered, expected, atol=1.0)


def test_the_quickstart_backend_is_calibrated_for_the_videos_its_sensors_play():
    """configs/quickstart: each sensor's video has its camera's size in the backend's calibration (the live
    backend drops every frame of a camera of another size as `wrong_size`: the Calib_qualisys.toml of the
    1088 images lost cam_01 and cam_02, whose videos are 1080 wide)."""
    from edgepose.backend.video_replay import find_videos, size_warnings
    from edgepose.proto import config
    folder = os.path.join(ROOT, "configs", "quickstart")
    calibration = config.load_backend_config(os.path.join(folder, "backend.yaml"))["calibration"]
    if not os.path.isfile(os.path.join(demo(), "videos", "cam04.mp4")) or not os.path.isfile(calibration):
        pytest.skip(f"{calibration} is missing: run `tools/fetch-pose2sim-demo.sh`")
    cameras = load_calibration(calibration)
    sources = {}
    for index in range(1, 5):
        sensor = config.load_sensor_config(os.path.join(folder, f"cam0{index}.yaml"))
        sources[sensor["sensor"]["id"]] = sensor["camera"]["source"]
    videos = find_videos(os.path.join(demo(), "videos"), [c.name for c in cameras])
    assert sorted(sources) == sorted(videos) == sorted(c.name for c in cameras)
    assert all(os.path.samefile(sources[name], video.path) for name, video in videos.items())
    assert size_warnings(videos, {c.name: c.size for c in cameras}) == []


def test_an_out_path_that_cannot_be_written_is_named_with_its_flag(tmp_path):
    """OSError came out as '[Errno 20] Not a directory: ...', naming neither OUT / --out nor the fix."""
    (tmp_path / "file").write_text("")
    (tmp_path / "folder.toml").mkdir()
    assert edgepose("sim", "detections", "--rig", "h36m", "--persons", "1", "--seconds", "0.2", "--out",
                    str(tmp_path / "sim")).returncode == 0
    calibration = str(tmp_path / "sim" / "calibration.toml")
    for out, reason in ((tmp_path / "file" / "x.toml", "Not a directory"), (tmp_path / "folder.toml", "Is a directory")):
        done = edgepose("calibration", "convert", calibration, str(out))
        assert done.returncode == 2 and done.stderr.strip().splitlines() == [
            f"edgepose: error: OUT {out}: cannot write it ({reason}); pick a writable path"]
    for out, reason in ((tmp_path / "file", "File exists"), (tmp_path / "file" / "x", "Not a directory")):
        done = edgepose("zones", "split", "--calibration", calibration, "--zones", "2", "--out", str(out))
        assert done.returncode == 2 and done.stderr.strip().splitlines() == [
            f"edgepose: error: --out {out}: cannot make the folder ({reason}); pick another folder"]


def test_a_folder_given_for_a_file_is_called_a_folder(tmp_path):
    """A folder as the calibration was 'no such calibration file'; as --actors-gt, scipy looked for FOLDER.mat
    and reported that missing."""
    done = edgepose("calibration", "convert", str(tmp_path), str(tmp_path / "x.toml"))
    assert done.returncode == 2 and done.stderr.strip().splitlines() == [
        f"edgepose: error: {tmp_path}: a folder: give the calibration file itself (.toml, .json, .yaml, .yml, .qca.txt)"]
    (tmp_path / "poses.jsonl").write_text('{"frame": 0, "persons": []}\n')
    done = edgepose("eval", str(tmp_path / "poses.jsonl"), "--actors-gt", str(tmp_path))
    assert done.returncode == 2 and done.stderr.strip().splitlines() == [
        f"edgepose: error: {tmp_path}: cannot read it: no such file, or a folder: pass the dataset's actorsGT.mat"]
