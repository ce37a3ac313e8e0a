"""`edgepose replay --videos` and `edgepose eval-video` end to end on real video: two cameras of the public
Pose2Sim recording cut to a few frames, the real models on the CPU, the real backend, real files."""
import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
from edgepose.backend import video_eval, video_replay
from edgepose.backend.pipeline import pipeline_from_config
from edgepose.proto.calibration import load_calibration
from edgepose.proto.config import parse_backend_config, parse_sensor_config
from helpers_devapp import models_config, write_video

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
POSE2SIM = os.path.join(ROOT, ".cache", "pose2sim")
CALIBRATION = os.path.join(POSE2SIM, "calibration", "Calib_qualisys.toml")
FRAMES = 6


def pose2sim():
    if not os.path.isfile(os.path.join(POSE2SIM, "videos", "cam04.mp4")):
        pytest.skip(f"the Pose2Sim demo recording is not in {POSE2SIM}: run `tools/fetch-pose2sim-demo.sh`")
    models_config()   # skips when the models are not fetched
    return POSE2SIM


def cut_clips(folder, names, frames=FRAMES):
    """The first `frames` frames of the Pose2Sim videos `names` (cam01, ...) as MJPG AVIs in `folder` (60 fps)."""
    for name in names:
        capture = cv2.VideoCapture(os.path.join(pose2sim(), "videos", name + ".mp4"))
        writer = None
        for _ in range(frames):
            ok, image = capture.read()
            assert ok
            if writer is None:
                writer = cv2.VideoWriter(str(folder / (name + ".avi")), cv2.VideoWriter_fourcc(*"MJPG"),
                                         capture.get(cv2.CAP_PROP_FPS), (image.shape[1], image.shape[0]))
            writer.write(image)
        writer.release()
        capture.release()
    return str(folder)


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    """The first FRAMES frames of cam01 and cam03 as cam01.avi, cam03.avi."""
    return cut_clips(tmp_path_factory.mktemp("videos"), ("cam01", "cam03"))


def edgepose(*args):
    done = subprocess.run([sys.executable, "-m", "edgepose.cli", "--log-level", "WARNING"] + list(args),
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return done


def test_videos_are_matched_to_calibration_cameras_by_name(clips):
    videos = video_replay.find_videos(clips, [c.name for c in load_calibration(CALIBRATION)])
    assert sorted(videos) == ["cam_01", "cam_03"]
    assert videos["cam_03"].path.endswith("cam03.avi") and videos["cam_03"].fps == 60.0
    assert videos["cam_01"].frames == FRAMES


def test_feedback_of_step_k_is_aimed_at_frame_k_plus_1_and_used_there(clips):
    cameras = load_calibration(CALIBRATION)
    videos = video_replay.find_videos(clips, [c.name for c in cameras])
    sensor = parse_sensor_config("{}")
    sensor["models"] = models_config()
    sensors = video_replay.sensor_pipelines(list(videos), sensor)
    pipeline = pipeline_from_config([c for c in cameras if c.name in videos], parse_backend_config("{}"),
                                    default_delay_s=1 / 60.0)
    steps = list(video_replay.replay_videos(videos, sensors, pipeline, start_ns=10 ** 12))
    assert [s.index for s in steps] == list(range(FRAMES))
    for step in steps:
        assert {f.source_index for f in step.frames.values()} == {step.index}
        assert {f.capture_ns for f in step.frames.values()} == {10 ** 12 + round(step.index * 1e9 / 60)}
    for step, after in zip(steps, steps[1:]):
        capture = next(iter(after.frames.values())).capture_ns
        for name, feedback in step.result.feedback.items():
            assert abs(feedback.target_ns - capture) <= 1, f"step {step.index} aims {name} elsewhere"
    assert steps[0].feedback == {"cam_01": "none", "cam_03": "none"}
    used = [name for step in steps[1:] for name, outcome in step.feedback.items() if outcome == "used"]
    assert used, "no sensor fused the backend's feedback: " + str([s.feedback for s in steps])
    ages = [f.feedback_age_ns for step in steps for f in step.frames.values() if f.feedback_age_ns is not None]
    assert ages and all(age == 0 for age in ages)   # used on the frame it was aimed at (the wire floors to 10 us)


def test_replay_videos_is_deterministic_numbered_by_video_frame_and_finds_the_person(clips, tmp_path):
    outputs = []
    for run in range(2):
        out = tmp_path / f"run{run}.jsonl"
        done = edgepose("replay", "--videos", clips, "--calibration", CALIBRATION, "--out", str(out), "--json",
                        "--min-hits", "1")
        outputs.append(out.read_text())
        summary = json.loads(done.stdout)
        assert summary["frames"] == FRAMES and summary["persons"] >= FRAMES - 1
        assert f"replay: {FRAMES}/{FRAMES} (100 %) done in" in done.stderr   # progress lines on a non-terminal
    assert outputs[0] == outputs[1]
    records = [json.loads(line) for line in outputs[0].splitlines()]
    assert [r["frame"] for r in records] == list(range(FRAMES))
    assert [r["t"] for r in records] == pytest.approx([k / 60.0 for k in range(FRAMES)], abs=1e-9)
    cameras = {c.name: c for c in load_calibration(CALIBRATION)}
    person = np.array([j for j in records[-1]["persons"][0]["joints"] if j is not None])
    pixels = cameras["cam_01"].project(person)
    assert np.all(cameras["cam_01"].in_front(person)) and np.all(cameras["cam_01"].in_image(pixels))

    off = tmp_path / "off.jsonl"
    summary = json.loads(edgepose("replay", "--videos", clips, "--calibration", CALIBRATION, "--out", str(off),
                                  "--json", "--no-feedback", "--frames", "3").stdout)
    assert summary["frames"] == 3 and summary["feedback"]["cam_01"] == {"none": 3}


def test_eval_video_reports_both_runs_against_the_openpose_reference(clips, tmp_path):
    done = edgepose("eval-video", "--videos", clips, "--calibration", CALIBRATION, "--reference",
                    os.path.join(POSE2SIM, "pose"), "--frames", "4", "--json", "--out-dir", str(tmp_path))
    results = json.loads(done.stdout)
    assert sorted(results) == ["common", "feedback", "no_feedback", "reference_floor"]
    floor = results.pop("reference_floor")      # the backend on the reference's own 2D
    assert 0 < floor["median_px"] < 100 and floor["joints"] > 0
    common = results.pop("common")              # the joints both runs have
    assert common["feedback"]["joints"] == common["no_feedback"]["joints"] > 0
    assert common["feedback"]["joints"] <= min(results[label]["joints"] for label in results)
    for label, report in results.items():
        assert report["replay"]["frames"] == 4 and (tmp_path / f"replay_{label}.jsonl").is_file()
        assert sorted(report["by_view"]) == ["cam_01", "cam_03"]
        assert 0 < report["mean_px"] < 200 and 0 < report["sensor_2d"]["median_px"] < 200
        assert report["joints"] > 0 and 0 < report["coverage"] <= 1
        assert set(report["by_class"]) == set(video_eval.CLASSES)


def test_reference_loads_openpose_body25b_into_coco17_by_frame_number():
    reference = video_eval.load_reference(os.path.join(pose2sim(), "pose"), ["cam_01", "cam_02", "cam_03", "cam_04"])
    assert sorted(reference) == ["cam_01", "cam_02", "cam_03", "cam_04"]
    assert sorted(reference["cam_02"]) == list(range(100))
    raw = json.load(open(os.path.join(POSE2SIM, "pose", "cam02_json", "cam02.0007.json")))
    body25b = np.array(raw["people"][0]["pose_keypoints_2d"]).reshape(-1, 3)
    assert np.array_equal(reference["cam_02"][7][0], body25b[:17])   # BODY_25B begins with COCO-17


def test_reference_joints_at_openposes_missing_marker_are_absent_whatever_their_confidence():
    reference = video_eval.load_reference(os.path.join(pose2sim(), "pose"), ["cam_01", "cam_02", "cam_03", "cam_04"])
    raw = json.load(open(os.path.join(POSE2SIM, "pose", "cam01_json", "cam01.0004.json")))
    nose = raw["people"][0]["pose_keypoints_2d"][:3]
    assert nose[0] == 0.0 and nose[2] > 0.6      # the recording's own defect: x = 0 with confidence 0.68
    assert reference["cam_01"][4][0, 0, 2] == 0.0 and reference["cam_01"][4][0, 1, 2] > 0.3
    marked = np.array([[[0.0, 5.0, 0.9], [3.0, 0.0, 0.8], [3.0, 4.0, 0.7]] + [[0.0, 0.0, 0.0]] * 14])
    assert video_eval.without_missing_markers(marked)[0, :3, 2].tolist() == [0.0, 0.0, 0.7]


def test_score_view_matches_persons_and_counts_what_the_estimate_lacks():
    reference = np.zeros((2, 17, 3))
    reference[0, :, :2], reference[1, :, :2] = 100.0, 500.0
    reference[..., 2] = 0.9
    reference[1, 3, 2] = 0.1                       # below min_conf: not scored
    estimated = np.full((1, 17, 2), 503.0)
    estimated[0, 5] = 504.0
    estimated[0, 6] = np.nan                       # a joint the estimate lacks
    errors, present = video_eval.score_view(estimated, reference, min_conf=0.3)
    assert np.all(np.isnan(errors[0]))             # the person nobody estimated
    assert errors[1, 0] == pytest.approx(3 * 2 ** 0.5) and errors[1, 5] == pytest.approx(4 * 2 ** 0.5)
    assert np.isnan(errors[1, 6]) and not present[1, 3]
    report = video_eval.summary({"cam": [(errors, present)]})
    assert report["joints"] == 15 and report["coverage"] == pytest.approx(15 / 33)
    assert report["median_px"] == pytest.approx(3 * 2 ** 0.5)
    assert report["by_class"]["shoulders"]["joints"] == 1
    # Limbs only (shoulders to ankles, hips and head left out): joints 5, 7 to 10, 13 to 16 of person 1.
    assert report["defined_alike"]["joints"] == 9
    assert report["defined_alike"]["mean_px"] == pytest.approx(np.nanmean(errors[1, [5, 7, 8, 9, 10, 13, 14, 15, 16]]))
    other = errors.copy()
    other[1, :4] = np.nan                          # a second run that lacks four more joints
    common = video_eval.on_common_joints({"a": {"cam": [(errors, present)]}, "b": {"cam": [(other, present)]}})
    assert common["a"]["joints"] == common["b"]["joints"] == 12   # the 15 of the first, less joints 0 to 2


def test_videos_of_other_rates_or_names_are_refused_with_the_fix(tmp_path):
    write_video(str(tmp_path / "cam1.avi"), frames=3, fps=30.0)
    write_video(str(tmp_path / "cam2.avi"), frames=3, fps=25.0)
    with pytest.raises(video_replay.VideoReplayError, match="re-encode them to one frame rate"):
        video_replay.find_videos(str(tmp_path), ["cam_1", "cam_2"])
    with pytest.raises(video_replay.VideoReplayError, match="the videos name 2 cameras"):
        video_replay.find_videos(str(tmp_path), ["left", "middle", "right"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(video_replay.VideoReplayError, match="no videos"):
        video_replay.find_videos(str(tmp_path / "empty"), ["cam_1"])
    with pytest.raises(video_replay.VideoReplayError, match="not a directory"):
        video_replay.find_videos(str(tmp_path / "missing"), ["cam_1"])
