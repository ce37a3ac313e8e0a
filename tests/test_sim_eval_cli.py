"""`edgepose eval` as a real subprocess over JSON-lines poses, against a simulator scene and actorsGT.mat."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from edgepose.backend.actors_gt import load_actors_gt
from edgepose.backend.evaluate import EvaluationError, read_poses_jsonl
from edgepose.backend.metrics import SHELF14
from edgepose.proto.joints import JOINT_INDEX
from edgepose.sim.scene import simulate
from helpers_geom import DATA, needs_data


def _run(*args):
    return subprocess.run([sys.executable, "-m", "edgepose.cli", "eval", *args], capture_output=True, text=True,
                          timeout=60)


def _write_poses(path, frames):
    with open(path, "w") as out:
        for f, persons in frames:
            record = {"frame": f, "t": f / 30.0, "persons": [
                {"id": i, "joints": [None if np.isnan(p).any() else p.tolist() for p in joints], "cov": []}
                for i, joints in enumerate(persons)]}
            out.write(json.dumps(record) + "\n")


@pytest.fixture(scope="module")
def scene_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("eval")
    scene = simulate((-2.0, -2.0, 2.0, 2.0), persons=3, seconds=2.0, seed=3)
    scene.save(str(folder / "gt.npz"))
    poses = scene.joints.copy()
    poses[:, :, JOINT_INDEX["left_wrist"], 0] += 0.05  # 50 mm off
    poses[::2, :, JOINT_INDEX["right_ankle"]] = np.nan  # missing in half the frames
    frames = [(f, poses[f][[2, 0]] if f % 10 == 0 else poses[f]) for f in range(len(poses))]  # person 1 lost
    _write_poses(str(folder / "poses.jsonl"), frames)
    return folder


def test_eval_against_the_simulator_ground_truth(scene_files):
    done = _run(str(scene_files / "poses.jsonl"), "--sim-gt", str(scene_files / "gt.npz"), "--json")
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert result["frames"] == 60
    assert result["recall"] == pytest.approx(1.0 - 6 / 180)
    assert result["mpjpe_mm"]["wrists"] == pytest.approx(25.0)  # left wrist 50 mm off, right exact
    assert result["mpjpe_mm"]["ankles"] == pytest.approx(0.0)  # missing joints are not errors
    # 174 matched person-frames, each with a 50 mm error; 84 of them (the even frames) lack an ankle.
    assert result["mpjpe_mm"]["average"] == pytest.approx(50.0 * 174 / (17 * 174 - 84))
    # Person 1: lost in 6 frames (matched to another person: all wrong); right lower leg missing in the
    # other 24 even frames; the 50 mm wrist error is within half the lower arm.
    assert result["pcp"]["per_actor"][1] == pytest.approx((54 * 10 - 24) / 600)
    assert result["pcp"]["per_actor"][0] == pytest.approx((60 * 10 - 30) / 600)
    table = _run(str(scene_files / "poses.jsonl"), "--sim-gt", str(scene_files / "gt.npz"))
    assert "MPJPE (mm)" in table.stdout and "PCP (%)" in table.stdout


def test_eval_can_take_frames_from_time(scene_files, tmp_path):
    # The same poses with 'frame' counting written sets from 100: only 't' (frame / 30 s) places them.
    lines = (scene_files / "poses.jsonl").read_text().splitlines()
    shifted = [json.dumps(dict(json.loads(line), frame=100 + i)) for i, line in enumerate(lines)]
    (tmp_path / "sets.jsonl").write_text("\n".join(shifted) + "\n")
    by_time = _run(str(tmp_path / "sets.jsonl"), "--sim-gt", str(scene_files / "gt.npz"), "--by-time", "--json")
    by_frame = _run(str(scene_files / "poses.jsonl"), "--sim-gt", str(scene_files / "gt.npz"), "--json")
    assert by_time.returncode == 0, by_time.stderr
    assert json.loads(by_time.stdout) == json.loads(by_frame.stdout)
    wrong = _run(str(tmp_path / "sets.jsonl"), "--sim-gt", str(scene_files / "gt.npz"))
    assert wrong.returncode == 2 and "no frame of the poses" in wrong.stderr


@needs_data
def test_eval_against_actors_gt_pcp(tmp_path):
    path = os.path.join(DATA, "shelf", "actorsGT.mat")
    gt = load_actors_gt(path)
    shelf = {name: i for i, name in enumerate(SHELF14)}
    frames = []
    for f in range(gt.shape[1]):
        persons = []
        for actor in gt[:, f]:
            if np.isnan(actor).any():
                continue
            coco = np.full((17, 3), np.nan)
            for name, j in JOINT_INDEX.items():
                if name in shelf:
                    coco[j] = actor[shelf[name]]
            persons.append(coco)
        frames.append((f, np.array(persons)))
    _write_poses(str(tmp_path / "poses.jsonl"), frames[1:])  # frame 0 has no poses at all
    done = _run(str(tmp_path / "poses.jsonl"), "--actors-gt", path, "--json")
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert result["frames"] == 3 and result["frames_without_poses"] == 1
    groups = result["pcp"]["per_group"]
    for limb in ("upper_arms", "lower_arms", "upper_legs", "lower_legs"):
        assert groups[limb][0] == pytest.approx(2 / 3)  # actor 1: frames 1, 2 right, frame 0 wrong
    assert groups["head"][0] == 0.0  # no head joints were given: parts with unknown ends are wrong
    assert result["pcp"]["per_actor"][1] is None  # actor 2 never present


def test_eval_errors_name_the_problem(tmp_path, scene_files):
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"frame": 0, "persons": [{"joints": [[0, 0]]}]}\n')
    done = _run(str(bad), "--sim-gt", str(scene_files / "gt.npz"))
    assert done.returncode == 2 and "bad.jsonl:1" in done.stderr and "17" in done.stderr
    done = _run(str(scene_files / "poses.jsonl"), "--sim-gt", str(tmp_path / "none.npz"))
    assert done.returncode == 2 and "not a simulator ground truth" in done.stderr
    done = _run(str(scene_files / "poses.jsonl"), "--actors-gt", "x.mat", "--frames", "10-20")
    assert done.returncode == 2 and "FIRST:LAST" in done.stderr
    with pytest.raises(EvaluationError, match="not JSON"):
        bad.write_text("{nope\n")
        read_poses_jsonl(str(bad))


@pytest.mark.parametrize("command", ["eval", "export"])
def test_a_poses_file_not_utf8_or_with_a_frame_twice_is_named_in_one_line(tmp_path, scene_files, command):
    """Random bytes gave a traceback in export and an error naming no file in eval; a frame written twice
    lost its first object without a word."""
    options = (["--sim-gt", str(scene_files / "gt.npz")] if command == "eval"
               else ["--format", "csv", "--out", str(tmp_path / "x.csv")])
    binary = tmp_path / "binary.jsonl"
    binary.write_bytes(b'{"frame": 0, "persons": []}\n\xf4\x90\x80\x80\n')
    done = subprocess.run([sys.executable, "-m", "edgepose.cli", command, str(binary), *options],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and done.stderr.strip().splitlines() == [
        f"edgepose: error: cannot read poses {binary}: not UTF-8 text (byte 28): pass a replay or demo JSONL"]
    lines = (scene_files / "poses.jsonl").read_text().splitlines()
    twice = tmp_path / "twice.jsonl"
    twice.write_text("\n".join(lines[:3] + [json.dumps(dict(json.loads(lines[3]), frame=1))] + lines[4:]) + "\n")
    done = subprocess.run([sys.executable, "-m", "edgepose.cli", command, str(twice), *options],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and done.stderr.strip().splitlines() == [
        f"edgepose: error: {twice}:4: frame 1 again (first on line 2): keep one object per frame"]


def test_a_ground_truth_that_is_empty_cut_or_has_no_frame_rate_is_named_in_one_line(tmp_path, scene_files):
    """An empty .npz, a cut one and a plain .npy gave tracebacks (EOFError, BadZipFile, TypeError); a NaN or
    negative fps was taken, and --by-time then failed on NaN or matched the wrong frames."""
    poses = str(scene_files / "poses.jsonl")
    data = dict(np.load(str(scene_files / "gt.npz")))
    cases = {"empty.npz": b"", "cut.npz": (scene_files / "gt.npz").read_bytes()[:300]}
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
    np.save(str(tmp_path / "plain.npy"), data["joints"])
    os.rename(str(tmp_path / "plain.npy"), str(tmp_path / "plain.npz"))
    for name in list(cases) + ["plain.npz"]:
        done = _run(poses, "--sim-gt", str(tmp_path / name), "--by-time")
        assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr[-2000:]
        assert done.stderr.startswith(f"edgepose: error: {tmp_path / name} is not a simulator ground truth")
    for fps in (np.nan, -30.0):
        np.savez(str(tmp_path / "fps.npz"), **dict(data, fps=np.array(fps)))
        done = _run(poses, "--sim-gt", str(tmp_path / "fps.npz"), "--by-time")
        assert done.returncode == 2 and done.stderr.strip().splitlines() == [
            f"edgepose: error: {tmp_path / 'fps.npz'}: fps must be a finite frame rate > 0, got {fps!r}"]


@needs_data
def test_a_frame_range_past_the_ground_truth_is_refused_at_once(scene_files):
    """The range's frames were listed before it was checked: 0:99999999999 ran out of time and memory."""
    done = _run(str(scene_files / "poses.jsonl"), "--actors-gt", os.path.join(DATA, "shelf", "actorsGT.mat"),
                "--frames", "0:99999999999")
    assert done.returncode == 2 and done.stderr.strip().splitlines() == [
        "edgepose: error: frames 0..99999999999 are not all within the ground truth's 3 frames (0..2): fix --frames"]


@pytest.mark.parametrize("gate", ["nan", "inf", "0", "-1"])
def test_a_matching_gate_that_is_not_a_positive_distance_is_refused(scene_files, gate):
    """--match-m -1 or nan matched nobody (recall 0, every pose a false positive) without a word."""
    done = _run(str(scene_files / "poses.jsonl"), "--sim-gt", str(scene_files / "gt.npz"), "--match-m", gate)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert "argument --match-m: --match-m must be a finite positive number, got %r" % gate in lines[0]
