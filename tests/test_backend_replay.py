"""Replay: loaders of recorded detections, camera-name matching, the restricted unpickler, and `edgepose
replay` as a subprocess on an OpenPose folder (synthetic truth) and on the Shelf fixture (PCP)."""
import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from edgepose.backend.detections import DetectionsError, load_openpose, load_voxelpose_pickle, match_cameras, normalise_name
from edgepose.backend.evaluate import read_poses_jsonl
from edgepose.backend.synthetic import ring_rig, walking_persons
from edgepose.proto.calibration import save_calibration
from edgepose.proto.joints import JOINT_SETS, TO_COCO17
from helpers_geom import DATA, FETCH_HINT, needs_data

pytestmark = pytest.mark.long_file   # tests/conftest.py: its file starts first in the parallel run

SHELF = Path(DATA or "missing", "shelf")


def edgepose(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "edgepose.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_camera_names_match_after_normalising():
    assert normalise_name("cam1_json") == normalise_name("cam_01") == normalise_name("Cam-001") == "cam1"
    assert normalise_name("view.10") == "view10"
    assert match_cameras(["cam2_json", "cam10_json", "cam1_json"], ["cam_10", "cam_01", "cam_02"]) == {
        "cam1_json": "cam_01", "cam2_json": "cam_02", "cam10_json": "cam_10"}
    # Names that do not match fall back to sorted order.
    assert match_cameras(["b", "a"], ["x", "y"]) == {"a": "x", "b": "y"}
    with pytest.raises(DetectionsError, match="one folder per calibration camera"):
        match_cameras(["a", "b", "c"], ["x", "y"])


class _Exploit:
    def __reduce__(self):
        return (os.system, ("echo pwned > /dev/null",))


def test_restricted_unpickler_refuses_code(tmp_path):
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"0_0": [_Exploit()]}))
    with pytest.raises(DetectionsError, match="not allowed"):
        load_voxelpose_pickle(str(path), ["0"])


@needs_data
def test_shelf_pickle_is_camera_then_frame():
    rec = load_voxelpose_pickle(str(SHELF / "pred_shelf_maskrcnn_hrnet_coco.pkl"), ["0", "1", "2", "3", "4"])
    assert len(rec.frames) == 3 and rec.mapping == {str(k): str(k) for k in range(5)}
    raw = pickle.loads((SHELF / "pred_shelf_maskrcnn_hrnet_coco.pkl").read_bytes())
    for (cam, frame) in ((0, 1), (3, 2)):
        persons = rec.frames[frame][str(cam)]
        assert len(persons.ids) == len(raw[f"{cam}_{frame}"])
        np.testing.assert_allclose(persons.joints[0], raw[f"{cam}_{frame}"][0]["pred"][:, :2])
        assert np.all(persons.cov[..., 0] > 0) and np.all(persons.cov[..., 1] == 0)


def test_feedback_fusion_leaves_absent_and_unmatched_joints():
    from edgepose.backend.replay import fuse_feedback
    from edgepose.proto.wire import Persons2D
    conf = np.full((2, 17), 0.5)   # not clearly seen: not protected
    conf[0, 3] = 0.0
    det = Persons2D(np.array([[0, 0, 10, 10.0], [100, 100, 110, 110]]), np.ones(2), np.arange(2),
                    np.zeros((2, 17, 2)), conf, np.tile([4.0, 0, 4.0], (2, 17, 1)))
    fb = Persons2D(np.array([[1, 1, 11, 11.0]]), np.ones(1), np.array([7]), np.full((1, 17, 2), 2.0),
                   np.full((1, 17), 0.8), np.tile([4.0, 1.0, 4.0], (1, 17, 1)))
    out = fuse_feedback(det, fb)
    assert out.conf[0, 0] > det.conf[0, 0]                           # matched: the feedback was fused
    np.testing.assert_array_equal(out.joints[0, 3], [0, 0])          # absent stays absent
    assert out.conf[0, 3] == 0.0
    np.testing.assert_array_equal(out.joints[1], det.joints[1])      # no overlapping feedback: unchanged
    np.testing.assert_array_equal(out.conf[1], det.conf[1])


def write_openpose(folder: Path, cameras, truth, layout="body25", noise_px=0.5, seed=0):
    """OpenPose JSON of the truth (T, P, 17, 3) seen by `cameras`, one `NAME_json` folder per camera."""
    rng = np.random.RandomState(seed)
    mapping = np.array(TO_COCO17[layout])
    size = len(JOINT_SETS[layout])
    for cam in cameras:
        sub = folder / (cam.name.replace("_0", "") + "_json")
        sub.mkdir(parents=True)
        for t, joints in enumerate(truth):
            people = []
            for person in joints:
                uv = cam.project(person) + rng.normal(0, noise_px, (17, 2))
                kp = np.zeros((size, 3))
                kp[mapping[mapping >= 0]] = np.column_stack([uv, np.full(17, 0.9)])[mapping >= 0]
                people.append({"person_id": [-1], "pose_keypoints_2d": kp.ravel().tolist()})
            (sub / f"video_{t:012d}_keypoints.json").write_text(json.dumps({"version": 1.3, "people": people}))


@pytest.mark.parametrize("layout", ["body25", "body25b", "coco17", "coco18"])
def test_openpose_folder_loads_in_coco17(tmp_path, layout):
    cameras = ring_rig(3)
    truth = walking_persons(2, 4)
    write_openpose(tmp_path, cameras, truth, layout=layout)
    rec = load_openpose(str(tmp_path), layout, [c.name for c in cameras])
    assert len(rec.frames) == 4 and rec.mapping == {"cam1_json": "cam1", "cam2_json": "cam2", "cam3_json": "cam3"}
    np.testing.assert_allclose(rec.frames[2]["cam2"].joints[1], cameras[1].project(truth[2, 1]), atol=3.0)


def test_openpose_errors_name_the_file_and_the_fix(tmp_path):
    cameras = ring_rig(3)
    write_openpose(tmp_path, cameras, walking_persons(1, 2))
    with pytest.raises(DetectionsError, match="layout"):
        load_openpose(str(tmp_path), "body99", ["cam1"])
    (tmp_path / "cam1_json" / "video_000000000000_keypoints.json").write_text("{\"people\": [{}]}")
    with pytest.raises(DetectionsError, match="not an OpenPose body25 keypoints file"):
        load_openpose(str(tmp_path), "body25", [c.name for c in cameras])


def test_replay_openpose_folder_end_to_end(tmp_path):
    cameras = ring_rig(4)
    for i, cam in enumerate(cameras):
        cam.name = f"cam_{i + 1:02d}"
    calibration = tmp_path / "rig.yaml"
    save_calibration(str(calibration), cameras)
    truth = walking_persons(2, 12, fps=10.0)
    write_openpose(tmp_path / "openpose", cameras, truth)
    out = tmp_path / "out.jsonl"
    run = edgepose("replay", "--calibration", str(calibration), "--openpose", str(tmp_path / "openpose"),
                   "--layout", "body25", "--fps", "10", "--out", str(out))
    assert run.returncode == 0, run.stderr
    assert "camera cam_01 <- cam1_json" in run.stderr and "camera cam_04 <- cam4_json" in run.stderr
    frames = [json.loads(line) for line in out.read_text().splitlines()]
    assert [f["frame"] for f in frames] == list(range(12))
    assert frames[5]["t"] == pytest.approx(0.5)
    late = frames[-1]
    assert len(late["persons"]) == 2
    for person in read_poses_jsonl(str(out))[11]:
        error = np.linalg.norm(truth[-1][:, None] - person[None], axis=-1).mean(axis=-1).min()
        assert error < 0.03   # 0.5 px noise at ~400 px focal, 5 m away: millimetres, plus the bone prior's pull
    assert all(len(p["cov"]) == 17 and len(p["cov"][0]) == 6 for p in late["persons"])


def test_replay_takes_the_skeleton_switch_from_the_config_and_the_flag_alike(tmp_path):
    cameras = ring_rig(4)
    for i, cam in enumerate(cameras):
        cam.name = f"cam_{i + 1:02d}"
    save_calibration(str(tmp_path / "rig.yaml"), cameras)
    write_openpose(tmp_path / "openpose", cameras, walking_persons(2, 8, fps=10.0))
    (tmp_path / "raw.yaml").write_text("skeleton_model: {enabled: false}\n")
    outputs = {}
    for name, extra in (("default", []), ("flag", ["--no-skeleton-model"]),
                        ("config", ["--config", str(tmp_path / "raw.yaml")])):
        out = tmp_path / (name + ".jsonl")
        run = edgepose("replay", "--calibration", str(tmp_path / "rig.yaml"), "--openpose", str(tmp_path / "openpose"),
                       "--layout", "body25", "--fps", "10", "--out", str(out), *extra)
        assert run.returncode == 0, run.stderr
        outputs[name] = out.read_text()
    assert outputs["config"] == outputs["flag"] != outputs["default"]


@pytest.fixture(scope="module")
def shelf_replay(tmp_path_factory):
    if not DATA:
        pytest.skip(FETCH_HINT)
    out = tmp_path_factory.mktemp("shelf") / "shelf.jsonl"
    run = edgepose("replay", "--calibration", str(SHELF / "calibration_shelf.json"), "--voxelpose-pickle",
                   str(SHELF / "pred_shelf_maskrcnn_hrnet_coco.pkl"), "--fps", "25", "--min-hits", "1",
                   "--out", str(out))
    assert run.returncode == 0, run.stderr
    return out


def test_shelf_replay_reprojects_onto_the_detections(shelf_replay):
    from edgepose.proto.calibration import load_calibration
    cameras = load_calibration(str(SHELF / "calibration_shelf.json"))
    rec = load_voxelpose_pickle(str(SHELF / "pred_shelf_maskrcnn_hrnet_coco.pkl"), [c.name for c in cameras])
    poses = read_poses_jsonl(str(shelf_replay))
    assert sorted(poses) == [0, 1, 2]
    for frame, detections in enumerate(rec.frames):
        complete = [p for p in poses[frame] if np.isfinite(p).all()]
        assert len(complete) >= 3     # the fixture's frames show three or four people
        for person in complete:
            agree = 0
            for cam in cameras:
                det = detections[cam.name]
                if not len(det.ids):
                    continue
                px = np.linalg.norm(det.joints - cam.project(person)[None], axis=-1)      # (P, 17)
                both = det.conf > 0.3
                # median over the joints: a person rebuilt from two views per joint (frame 1, three views whose
                # heads and limbs disagree) is still its detection in a view where a few joints are off
                median = [np.median(px[i][both[i]]) if both[i].any() else np.inf for i in range(len(px))]
                agree += min(median) < 15.0
            assert agree >= 2


def test_shelf_pcp_against_actors_gt(shelf_replay):
    from edgepose.backend.actors_gt import load_actors_gt
    from edgepose.backend.evaluate import evaluate_actors
    gt = load_actors_gt(str(SHELF / "actorsGT.mat"))
    result = evaluate_actors(read_poses_jsonl(str(shelf_replay)), gt, "shelf")
    print("Shelf fixture PCP:", result["pcp"])
    assert result["frames"] == 3 and result["frames_without_poses"] == 0
    # The fixture's ground truth is not of its detections' frames (its README): the PCP measures no accuracy
    # here, but each actor must be scored on the frames it is present in, and an absent one not at all.
    present = np.isfinite(gt).all(axis=(2, 3))
    assert result["pcp"]["frames_per_actor"] == present.sum(axis=1).tolist()
    assert [score is None for score in result["pcp"]["per_actor"]] == (~present.any(axis=1)).tolist()


def test_every_reader_gives_the_same_bytes_and_the_costs_per_frame(tmp_path):
    cameras = ring_rig(4)
    save_calibration(str(tmp_path / "rig.toml"), cameras)
    write_openpose(tmp_path / "openpose", cameras, walking_persons(2, 10, fps=10.0), layout="coco17")
    outputs = {}
    for name, reader in (("process", "process"), ("again", "process"), ("thread", "thread"), ("inline", "inline")):
        out = tmp_path / (name + ".jsonl")
        run = edgepose("replay", "--calibration", str(tmp_path / "rig.toml"), "--openpose", str(tmp_path / "openpose"),
                       "--layout", "coco17", "--fps", "10", "--out", str(out), "--reader", reader, "--json")
        assert run.returncode == 0, run.stderr
        outputs[name] = out.read_bytes()
        summary = json.loads(run.stdout)
        stages = summary["stage_ms_per_frame"]
        assert summary["frames"] == 10 and summary["reader"] == reader and summary["persons"] > 0
        assert set(stages) == {"read", "feedback", "sync", "fusion", "write", "total"}
        assert stages["total"] == pytest.approx(sum(v for k, v in stages.items() if k != "total"), abs=0.05)
        assert "fusion step" in run.stderr and f"({reader})" in run.stderr
    assert outputs["process"] == outputs["again"] == outputs["thread"] == outputs["inline"]
    assert len(outputs["process"].splitlines()) == 10


def test_a_bad_file_met_by_the_reader_process_is_named(tmp_path):
    cameras = ring_rig(3)
    save_calibration(str(tmp_path / "rig.toml"), cameras)
    write_openpose(tmp_path / "openpose", cameras, walking_persons(1, 30, fps=10.0))
    bad = tmp_path / "openpose" / "cam2_json" / "video_000000000021_keypoints.json"
    bad.write_text('{"people": [{"pose_keypoints_2d": [1, 2]}]}')
    run = edgepose("replay", "--calibration", str(tmp_path / "rig.toml"), "--openpose", str(tmp_path / "openpose"),
                   "--layout", "body25", "--fps", "10", "--out", str(tmp_path / "out.jsonl"))
    assert run.returncode == 2 and str(bad) in run.stderr and "not an OpenPose body25 keypoints file" in run.stderr
    assert len((tmp_path / "out.jsonl").read_text().splitlines()) == 21   # the frames before it are written


@pytest.mark.parametrize("fps", ["nan", "inf", "1e300", "1e-300", "0", "-5"])
def test_a_frame_rate_outside_what_the_clock_holds_is_refused_in_one_line(tmp_path, fps):
    """--fps nan gave a message about delays, inf and 1e300 a traceback (every frame at one time: no frame
    set), 1e-300 an overflow traceback."""
    cameras = ring_rig(3)
    save_calibration(str(tmp_path / "rig.toml"), cameras)
    write_openpose(tmp_path / "openpose", cameras, walking_persons(1, 3, fps=10.0))
    run = edgepose("replay", "--calibration", str(tmp_path / "rig.toml"), "--openpose", str(tmp_path / "openpose"),
                   "--layout", "body25", "--fps", fps, "--out", str(tmp_path / "out.jsonl"))
    assert run.returncode == 2 and "Traceback" not in run.stderr, run.stderr[-2000:]
    assert run.stderr.strip().splitlines()[-1] == (f"edgepose: error: --fps {float(fps)!r}: give the recording's "
                                                   "frame rate, from 0.001 to 1e+06 frames per second")


def test_a_person_with_the_values_of_two_is_refused_not_split(tmp_path):
    """The keypoints were reshaped file-wide: one person listing 2 x 17 x 3 values became two persons, and 25
    COCO-17 persons read as body25 became 17 body25 persons, without a word."""
    cameras = ring_rig(3)
    save_calibration(str(tmp_path / "rig.toml"), cameras)
    write_openpose(tmp_path / "openpose", cameras, walking_persons(1, 3, fps=10.0), layout="coco17")
    bad = tmp_path / "openpose" / "cam2_json" / "video_000000000001_keypoints.json"
    person = json.loads(bad.read_text())["people"][0]["pose_keypoints_2d"]
    bad.write_text(json.dumps({"people": [{"pose_keypoints_2d": person * 2}]}))
    run = edgepose("replay", "--calibration", str(tmp_path / "rig.toml"), "--openpose", str(tmp_path / "openpose"),
                   "--layout", "coco17", "--fps", "10", "--out", str(tmp_path / "out.jsonl"))
    assert run.returncode == 2 and "Traceback" not in run.stderr, run.stderr[-2000:]
    assert run.stderr.strip().splitlines()[-1] == (
        f"edgepose: error: {bad}: not an OpenPose coco17 keypoints file (ValueError: cannot reshape array of size "
        '102 into shape (1,51)); expected {"people": [{"pose_keypoints_2d": [x, y, c] * 17}]}')
    assert len((tmp_path / "out.jsonl").read_text().splitlines()) == 1   # the frame before it is written


def test_a_camera_numbered_apart_from_the_others_is_refused_not_replayed_for_ever(tmp_path):
    """Frames run from the first number of all cameras to the last: one camera numbered from 9000000 and the
    others from 0 made a replay of 9 million frames, each seen by one camera (an hour of empty frames)."""
    cameras = ring_rig(3)
    save_calibration(str(tmp_path / "rig.toml"), cameras)
    write_openpose(tmp_path / "openpose", cameras, walking_persons(1, 3, fps=10.0))
    for path in sorted((tmp_path / "openpose" / "cam3_json").iterdir()):
        number = int(path.name.split("_")[1])
        path.rename(path.with_name(f"video_{9000000 + number:012d}_keypoints.json"))
    run = edgepose("replay", "--calibration", str(tmp_path / "rig.toml"), "--openpose", str(tmp_path / "openpose"),
                   "--layout", "body25", "--fps", "10", "--out", str(tmp_path / "out.jsonl"), timeout=60)
    assert run.returncode == 2 and run.stderr.strip().splitlines()[-1] == (
        f"edgepose: error: {tmp_path / 'openpose'}: camera folder cam3_json holds frames 9000000..9000002, which no "
        "other camera's cover (cam1_json 0..2, cam2_json 0..2): number every camera's files of one recording alike")
