"""The realistic detection simulator: a written recording reads back with the real loaders, the measured
error rates are the configured ones, and the metric error grows with depth."""
import os
import subprocess
import sys

import numpy as np
import pytest
import yaml
from edgepose.backend.detections import load_openpose
from edgepose.cli.main import main
from edgepose.proto.calibration import load_calibration
from edgepose.sim.detection_model import DetectionErrors, simulate_detections
from edgepose.sim.detection_stats import measure
from edgepose.sim.recording import LAYOUT
from edgepose.sim.rigs import make_rig
from edgepose.sim.scene import Scene, simulate

RATES = dict(swap_rate=0.05, swap_side_rate=0.0, flip_rate=0.0, miss_rate=0.05, person_miss_rate=0.1,
             false_positive_rate=0.5, false_positive_s=0.2, min_size_px=0.0)


def _record(tmp_path, *options, seconds="4", fps="15", persons="4"):
    out = str(tmp_path / "rec")
    assert main(["sim", "detections", "--rig", "large_room", "--persons", persons, "--seconds", seconds,
                 "--fps", fps, "--seed", "3", "--out", out] + list(options)) == 0
    return out


def _loaded_frames(out):
    cameras = load_calibration(os.path.join(out, "calibration.toml"))
    recording = load_openpose(os.path.join(out, "pose"), LAYOUT, [c.name for c in cameras])
    frames = [{cam: np.concatenate([p.joints, p.conf[..., None]], axis=-1) for cam, p in frame.items()}
              for frame in recording.frames]
    return cameras, recording, frames


def test_recording_reads_back_with_the_replay_loaders(tmp_path):
    out = _record(tmp_path, seconds="2")
    rig = make_rig("large_room")
    scene = simulate(rig.area, persons=4, seconds=2.0, fps=15.0, seed=3)
    expected = simulate_detections(rig.cameras, scene, DetectionErrors(), seed=3)
    cameras, recording, frames = _loaded_frames(out)
    assert [c.name for c in cameras] == rig.cameras.names
    for cam, want in zip(cameras, rig.cameras):
        assert np.allclose(cam.K, want.K) and np.allclose(cam.R, want.R) and np.allclose(cam.t, want.t)
    assert recording.mapping == {f"{c}_json": c for c in rig.cameras.names}
    assert len(frames) == len(scene.joints) == 30
    for c, dets in enumerate(expected):
        for t in range(30):
            want = dets.frame(t)
            got = frames[t][rig.cameras.names[c]]
            assert got.shape == want.shape
            assert np.allclose(got, want, atol=1e-3)
    truth = Scene.load(os.path.join(out, "gt.npz"))
    assert np.array_equal(truth.joints, scene.joints) and truth.fps == 15.0


def test_refuses_to_write_over_a_recording(tmp_path, capsys):
    out = _record(tmp_path, seconds="1")
    assert main(["sim", "detections", "--out", out, "--seconds", "1"]) == 2
    assert "already holds a recording" in capsys.readouterr().err


def test_measured_rates_match_the_configured_ones(tmp_path):
    path = tmp_path / "errors.yaml"
    path.write_text(yaml.safe_dump(RATES))
    out = _record(tmp_path, "--errors", str(path), seconds="6")
    cameras, _, frames = _loaded_frames(out)
    m = measure(frames, cameras, Scene.load(os.path.join(out, "gt.npz")))
    assert m["view_frames"] == 16 * 90
    assert m["false_positives_per_view_frame"] == pytest.approx(RATES["false_positive_rate"], rel=0.3)
    assert m["person_miss_rate"] == pytest.approx(RATES["person_miss_rate"], rel=0.4)
    assert m["joint_miss_rate"]["body"] == pytest.approx(RATES["miss_rate"], rel=0.3)
    assert m["swap_rate"] == pytest.approx(RATES["swap_rate"], rel=0.4)
    errors = DetectionErrors()
    mid = next(b for b in m["by_conf"] if b["conf"] == [0.5, 0.7])
    expected = errors.sigma_rel * (1.0 + errors.sigma_conf_gain * 0.4)
    assert mid["sigma_rel"] == pytest.approx(expected, rel=0.25)
    # Lower confidence, larger and more often gross errors (as on the real detections).
    low, high = m["by_conf"][1], m["by_conf"][3]
    assert low["sigma_rel"] > high["sigma_rel"] and low["gross"] > high["gross"]


def test_metric_error_grows_with_depth():
    rig = make_rig("large_room")
    scene = simulate(rig.area, persons=4, seconds=6.0, fps=15.0, seed=5)
    dets = simulate_detections(rig.cameras, scene, DetectionErrors(), seed=5)
    frames = [{c.name: d.frame(t) for c, d in zip(rig.cameras, dets)} for t in range(len(scene.joints))]
    by_depth = measure(frames, rig.cameras, scene)["by_depth"]
    assert by_depth[0]["depth_m"][1] <= 6.0 and by_depth[-1]["depth_m"][0] >= 12.0
    assert by_depth[-1]["median_error_mm"] > 1.3 * by_depth[0]["median_error_mm"]
    errors = [b["median_error_mm"] for b in by_depth]
    assert errors == sorted(errors)


def test_clean_detections_are_exact_projections(tmp_path):
    out = _record(tmp_path, "--clean", seconds="2")
    cameras, _, frames = _loaded_frames(out)
    scene = Scene.load(os.path.join(out, "gt.npz"))
    m = measure(frames, cameras, scene)
    assert m["false_positives_per_view_frame"] == 0 and m["person_miss_rate"] == 0 and m["swap_rate"] == 0
    assert m["joint_miss_rate"]["body"] == 0 and m["joint_miss_rate"]["hidden"] == 0
    assert all(b["median_error_mm"] < 0.05 for b in m["by_depth"])
    assert {float(c) for f in frames for k in f.values() for c in k[..., 2].ravel()} <= {0.0, 1.0}


def test_same_seed_same_detections_other_seed_others():
    rig = make_rig("shelf")
    scene = simulate(rig.area, persons=3, seconds=2.0, fps=15.0, seed=1)
    a, b = (simulate_detections(rig.cameras, scene, seed=7) for _ in range(2))
    c = simulate_detections(rig.cameras, scene, seed=8)
    assert all(np.array_equal(x.keypoints, y.keypoints) for x, y in zip(a, b))
    assert not np.allclose(a[0].keypoints[..., :2], c[0].keypoints[..., :2])


def test_error_model_refuses_bad_values(tmp_path, capsys):
    with pytest.raises(ValueError, match="swap_rate"):
        DetectionErrors(swap_rate=-0.1)
    with pytest.raises(ValueError, match="miss_rate"):
        DetectionErrors(miss_rate=1.5)
    path = tmp_path / "errors.yaml"
    path.write_text("swap_rat: 0.1\n")
    assert main(["sim", "detections", "--out", str(tmp_path / "x"), "--errors", str(path)]) == 2
    assert "swap_rat" in capsys.readouterr().err


def test_simulates_the_cameras_of_a_calibration_file(tmp_path, capsys):
    from edgepose.proto.calibration import save_calibration

    rig = make_rig("shelf")
    path = str(tmp_path / "mine.yaml")
    save_calibration(path, list(rig.cameras))
    out = str(tmp_path / "rec")
    assert main(["sim", "detections", "--calibration", path, "--out", out, "--seconds", "1"]) == 2
    assert "--area" in capsys.readouterr().err
    assert main(["sim", "detections", "--calibration", path, "--area=-1.4,-1.8,2.2,1.6", "--persons", "2",
                 "--seconds", "1", "--out", out]) == 0
    cameras, recording, frames = _loaded_frames(out)
    assert [c.name for c in cameras] == rig.cameras.names and len(frames) == 30
    assert sum(len(k) for f in frames for k in f.values()) > 30 * 5  # two persons seen in most views
    assert Scene.load(os.path.join(out, "gt.npz")).area == (-1.4, -1.8, 2.2, 1.6)


def test_errors_names_a_missing_file_as_one(tmp_path, capsys):
    """--errors takes a YAML file: text given in its place is named as a file that is not there, with the form
    the file takes (the help's example is a line of it)."""
    assert main(["sim", "detections", "--out", str(tmp_path / "x"), "--errors", "swap_rate: 0.02"]) == 2
    err = capsys.readouterr().err
    assert "--errors swap_rate: 0.02: cannot read the file (No such file or directory)" in err
    assert "give a YAML file of DetectionErrors fields" in err and not (tmp_path / "x").exists()


@pytest.mark.parametrize("value, shown", [("abc", "'abc'"), ("true", "True"), ("[1]", "[1]")])
def test_an_error_field_that_is_no_number_is_named_with_its_file(tmp_path, value, shown):
    """'swap_rate: abc' failed in numpy ('ufunc isfinite not supported for the input types'), naming neither
    the file nor the field; 'true' was taken as 1."""
    path = tmp_path / "errors.yaml"
    path.write_text("swap_rate: %s\n" % value)
    result = subprocess.run([sys.executable, "-m", "edgepose.cli", "sim", "detections", "--out", str(tmp_path / "x"),
                             "--errors", str(path)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and result.stderr.strip().splitlines() == [
        "edgepose: error: %s: detection error swap_rate = %s: must be a finite number >= 0" % (path, shown)]


@pytest.mark.parametrize("command", [["sim", "detections", "--rig", "h36m", "--persons", "1", "--seconds", "0.2"],
                                     ["bench", "zones", "--no-live", "--seconds", "0.2"]])
def test_an_out_folder_that_cannot_be_made_is_refused_before_simulating(tmp_path, command):
    """A file as --out (or on the way to it) raised NotADirectoryError as a traceback, after the simulation."""
    (tmp_path / "file").write_text("")
    for out, reason in ((tmp_path / "file", "File exists"), (tmp_path / "file" / "rec", "Not a directory")):
        result = subprocess.run([sys.executable, "-m", "edgepose.cli", *command, "--out", str(out)],
                                capture_output=True, text=True, timeout=120)
        assert result.returncode == 2 and result.stderr.strip().splitlines() == [
            f"edgepose: error: --out {out}: cannot write there ({reason}): pick a writable folder"]


@pytest.mark.parametrize("area", ["0,0,1,inf", "-inf,-2,2,2", "nan,-2,2,2"])
def test_an_area_that_is_not_finite_is_refused_as_an_area(tmp_path, area):
    """An infinite corner passed 'X0 < X1' and failed in the simulator as 'too small for a margin'."""
    from edgepose.proto.calibration import save_calibration

    path = str(tmp_path / "mine.yaml")
    save_calibration(path, list(make_rig("shelf").cameras))
    result = subprocess.run([sys.executable, "-m", "edgepose.cli", "sim", "detections", "--calibration", path,
                             "--area=" + area, "--out", str(tmp_path / "rec")], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 2 and result.stderr.strip().splitlines() == [
        f"edgepose: error: --area {area!r}: use X0,Y0,X1,Y1 in metres with X0 < X1 and Y0 < Y1, e.g. -2,-1,0.5,1"]


def test_more_persons_than_the_floor_holds_are_refused_as_the_demo_does(tmp_path):
    """sim detections took any --persons: 1000 on the h36m rig's 4 x 4 m wrote a ground truth with 193868 NaN
    coordinates (persons pushed into one place against the walls) and exited 0."""
    result = subprocess.run([sys.executable, "-m", "edgepose.cli", "sim", "detections", "--rig", "h36m", "--persons",
                             "9", "--seconds", "0.2", "--out", str(tmp_path / "rec")], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 2 and result.stderr.strip().splitlines() == [
        "edgepose: error: --persons 9: the h36m rig's floor (4 x 4 m) holds at most 8 walking persons (2 m^2 each): "
        "use fewer, or a larger area"]
    assert not (tmp_path / "rec").exists()
