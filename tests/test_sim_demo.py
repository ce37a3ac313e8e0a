"""`edgepose demo` and `edgepose tune-feedback` end to end: real processes (backend, simulated sensors) on
loopback, real sockets, the report files; and the demo in simulated time (`--sim-time`: the same pipelines
and messages in one process), where what the demo claims (feedback lowers the 3D error) is asserted on fixed
seeds, as its figures there do not depend on the machine's load."""
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from edgepose.sim.demo import SceneSpec, frame_index, free_ports
from edgepose.sim.demo_report import CLASSES
from edgepose.sim.sensor import SimulatedCamera
from edgepose.sim.sensor_model import SimulatedPoseNet

pytestmark = pytest.mark.long_file   # tests/conftest.py: its file starts first in the parallel run

pytest.importorskip("matplotlib", reason="the demo's plots need matplotlib: pip install -e '.[backend]'")


def _edgepose(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "edgepose.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def demo_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    result = _edgepose("demo", "--persons", "1", "--seconds", "3", "--out", str(out), "--json")
    assert result.returncode == 0, result.stderr[-3000:]
    return json.loads(result.stdout), out


def test_demo_report_has_both_runs_with_poses(demo_report):
    report, out = demo_report
    assert set(report["runs"]) == {"feedback", "no_feedback"}
    for name, run in report["runs"].items():
        assert run["skeleton_messages"] > 0, name
        assert run["frames_2d"] > 0, name
        assert set(CLASSES) <= set(run["jdr_2d"]) and set(CLASSES) <= set(run["mpjpe_mm"])
        assert math.isfinite(run["mpjpe_mm"]["average"]) and 0 < run["mpjpe_mm"]["average"] < 500, name
        assert 0 < run["jdr_2d"]["average"] <= 1, name
        assert run["bytes_per_person_per_s"]["frame2d"] > 0
    fb, nofb = report["runs"]["feedback"], report["runs"]["no_feedback"]
    assert fb["feedback_used_fraction"] > 0.3   # the loop was closed: sensors fused the backend's feedback
    assert nofb["feedback_used_fraction"] == 0
    assert fb["latency_ms"]["capture_to_feedback"]["count"] > 0
    assert fb["latency_ms"]["capture_to_feedback"]["median"] > 0
    assert nofb["latency_ms"]["capture_to_feedback"]["count"] == 0


def test_demo_writes_its_files(demo_report):
    report, out = demo_report
    for name in ("report.json", "report.md", "per_joint.png", "error_over_time.png"):
        assert os.path.getsize(os.path.join(out, name)) > 0, name
    with open(os.path.join(out, "report.json")) as handle:
        assert json.load(handle)["runs"]["feedback"]["mpjpe_mm"] == report["runs"]["feedback"]["mpjpe_mm"]
    with open(os.path.join(out, "report.md")) as handle:
        text = handle.read()
    assert "3D MPJPE (mm) w fb" in text and "3D MPJPE difference" in text and "verdict: feedback" in text


def test_demo_verdict_matches_its_figures_and_its_poses_evaluate(demo_report):
    report, out = demo_report
    verdict, runs = report["verdict"], report["runs"]
    change = runs["feedback"]["mpjpe_mm"]["average"] - runs["no_feedback"]["mpjpe_mm"]["average"]
    assert verdict["mpjpe_mm_difference"]["average"] == pytest.approx(change)
    assert verdict["feedback_helped"] == (change < 0)
    behind = any("behind real time" in w for w in verdict["warnings"])
    assert verdict["fair"] == (not behind) and ("not a fair comparison" in verdict["text"]) == behind
    worse = [c for c in CLASSES if verdict["mpjpe_mm_difference"][c] is not None
             and verdict["mpjpe_mm_difference"][c] > 1.0]
    assert bool(worse) == any("worse for" in w for w in verdict["warnings"])
    result = _edgepose("eval", os.path.join(out, "poses_feedback.jsonl"), "--sim-gt",
                       os.path.join(out, "ground_truth.npz"), "--json")
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["mpjpe_mm"]["average"] > 0


def test_demo_refuses_what_it_cannot_do_before_running():
    result = _edgepose("demo", "--out", "/proc/nope", "--seconds", "1")
    assert result.returncode == 2 and "--out /proc/nope: cannot write there" in result.stderr
    result = _edgepose("demo", "--persons", "100", "--seconds", "1")
    assert result.returncode == 2 and "holds at most" in result.stderr


def test_tune_feedback_runs_its_trials():
    """In simulated time: the live closed loop it would otherwise run is the demo's, tested above."""
    result = _edgepose("tune-feedback", "--persons", "1", "--seconds", "2", "--trials", "2", "--json", "--sim-time")
    assert result.returncode == 0, result.stderr[-3000:]
    tuned = json.loads(result.stdout)
    assert len(tuned["trials"]) == 2
    assert all(t["alpha"] + t["beta"] < 1 for t in tuned["trials"])
    assert (tuned["alpha"], tuned["beta"]) in [(t["alpha"], t["beta"]) for t in tuned["trials"]]


def test_bad_options_are_refused():
    result = _edgepose("demo", "--alpha", "0.5", "--beta", "0.6")
    assert result.returncode == 2 and "alpha + beta < 1" in result.stderr
    assert _edgepose("demo", "--persons", "0").returncode == 2


@pytest.mark.parametrize("command", [["demo", "--sim-time"], ["tune-feedback", "--sim-time"], ["bench", "sim"],
                                     ["bench", "zones", "--no-live"], ["sim", "detections"]])
@pytest.mark.parametrize("length", [["--seconds", "inf"], ["--seconds", "nan"], ["--seconds", "0.01"],
                                    ["--seconds", "1e9"]])
def test_a_scene_length_that_is_not_finite_or_makes_no_frame_is_refused_in_one_line(tmp_path, command, length):
    """NaN and inf passed the positive checks, and 0.01 s (no frame at 15 or 30 fps) reached the simulator:
    tracebacks (cannot convert NaN, infinity to integer; need at least one array to stack); 1e9 s ran out of
    memory."""
    out = ["--out", str(tmp_path / "out")] if command[0] in ("demo", "sim") else []
    result = _edgepose(*command, *length, *out, timeout=60)
    assert result.returncode == 2, result.stderr[-2000:]
    assert "Traceback" not in result.stderr
    assert "--seconds" in result.stderr or "s at " in result.stderr


class _FakeClock:
    """A wall clock that moves only when slept on (UTC ns)."""

    def __init__(self, now_ns: int):
        self.now_ns = now_ns

    def __call__(self) -> int:
        return self.now_ns

    def sleep(self, seconds: float) -> None:
        self.now_ns += int(round(seconds * 1e9))


def test_simulated_camera_paces_frames_from_the_start_time():
    net = SimulatedPoseNet.from_rig("h36m", 0, seed=1, persons=1, seconds=0.5, fps=20.0)
    clock = _FakeClock(1_000_000_000)
    start = clock() + 50_000_000
    camera = SimulatedCamera(net, start, 20.0, clock=clock, sleep=clock.sleep)
    first = camera.read()
    assert first.image.frame_index == 0 and first.capture_ns == start and clock() >= start
    clock.sleep(0.2)  # a late reader skips to the current frame, as a camera would
    late = camera.read()
    assert late.image.frame_index == 4 and late.capture_ns == start + 4 * 50_000_000
    assert frame_index(late.capture_ns, start, 20.0) == late.image.frame_index
    indices = [late.image.frame_index]
    while True:
        frame = camera.read()
        if frame is None:
            break
        indices.append(frame.image.frame_index)
    assert indices == list(range(4, net.frames))


def test_free_ports_are_distinct():
    ports = free_ports(4)
    assert len(set(ports)) == 4 and all(p > 0 for p in ports)
    assert SceneSpec().rig == "h36m"


def _sim_time_demo(out, *args):
    result = _edgepose("demo", "--sim-time", "--out", str(out), "--json", *args, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    return json.loads(result.stdout)


@pytest.mark.parametrize("rig, persons", [("h36m", "1"), ("shelf", "3")])
def test_feedback_lowers_the_3d_error_in_simulated_time(tmp_path, rig, persons):
    # shelf: three persons in a 5-camera room overlap in every view, so each crop holds more than one person
    # and feedback must reach the crop of the person it is for.
    report = _sim_time_demo(tmp_path, "--rig", rig, "--persons", persons, "--seconds", "4", "--seed", "0")
    assert report["settings"]["clock"] == "sim"
    fb, nofb = report["runs"]["feedback"], report["runs"]["no_feedback"]
    assert fb["feedback_used_fraction"] > 0.9 and nofb["feedback_used_fraction"] == 0
    assert fb["sensor_fps"] == pytest.approx(report["settings"]["fps"])   # never behind: simulated time
    assert fb["mpjpe_mm"]["average"] < nofb["mpjpe_mm"]["average"]
    assert report["verdict"]["feedback_helped"] and "lowered" in report["verdict"]["text"]
    assert report["verdict"]["fair"] and not any("behind real time" in w for w in report["verdict"]["warnings"])


def test_simulated_time_runs_are_deterministic(tmp_path):
    from edgepose.proto.wire import decode_frame2d, decode_skeletons3d
    from edgepose.sim.demo import LoopOptions
    from edgepose.sim.lockstep import run_lockstep

    spec = SceneSpec(rig="h36m", persons=2, seconds=1.5, seed=3)
    runs = [run_lockstep(spec, LoopOptions(), str(tmp_path / str(i))) for i in range(2)]
    for a, b in zip(*(run.skeletons for run in runs)):
        sa, sb = decode_skeletons3d(a[1]), decode_skeletons3d(b[1])
        assert a[0] == b[0] and sa.time_ns == sb.time_ns
        assert np.array_equal(sa.joints, sb.joints) and np.array_equal(sa.conf, sb.conf)
    assert len(runs[0].skeletons) == len(runs[1].skeletons) == int(spec.seconds * spec.fps)
    assert len(runs[0].frames) == len(runs[1].frames) == 4 * len(runs[0].skeletons)  # h36m: 4 cameras, each set
    for a, b in zip(*(run.frames for run in runs)):
        fa, fb = decode_frame2d(a[1]), decode_frame2d(b[1])
        assert (fa.sensor_id, fa.capture_ns, fa.feedback_age_ns) == (fb.sensor_id, fb.capture_ns, fb.feedback_age_ns)
        assert np.array_equal(fa.persons.joints, fb.persons.joints)
    # Once the backend has learnt the loop's delay, the feedback each frame used was the prediction for that
    # frame's capture (age 0: latency compensated); before, it is the one sent last, a part of a frame old.
    frames = [decode_frame2d(p) for _, p in runs[0].frames]
    settled = [f.feedback_age_ns for f in frames if f.capture_ns - frames[0].capture_ns >= 0.5e9]
    assert len(settled) >= len(frames) // 2   # the last second of the 1.5 s
    assert all(age is not None and age < 1_000_000 for age in settled)


@pytest.mark.parametrize("command", [["demo", "--sim-time"], ["tune-feedback", "--sim-time"], ["bench", "sim"],
                                     ["bench", "zones", "--no-live"], ["bench", "chaos"], ["sim", "detections"]])
@pytest.mark.parametrize("value", ["-1", str(2 ** 32)])
def test_a_seed_numpy_cannot_take_is_refused_naming_the_flag(tmp_path, command, value):
    """numpy's 'Seed must be between 0 and 2**32 - 1' came as a traceback (demo, tune-feedback, bench chaos)
    or as a one-liner naming no flag (bench zones, sim detections; bench sim blamed --seconds)."""
    result = _edgepose(*command, "--seed", value, *(["--out", str(tmp_path / "out")] if command[0] == "sim" else []),
                       timeout=60)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2 and len(lines) == 1, result.stderr[-2000:]
    assert "argument --seed: --seed must be an integer from 0 to 4294967295, got '%s'" % value in lines[0]
