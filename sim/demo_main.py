"""`edgepose demo`: the closed loop with and without feedback on the same scene, the paper's ablation (Table V),
and the report (table, report.json, report.md, plots).

Ablation rows without feedback replay the recorded Frame2D of the live run without feedback through the
backend's `Pipeline` (offline, `backend.replay`), so they differ only in the component switched off: raw
triangulation (no skeleton model), and heatmap covariances replaced by isotropic ones from the confidence
alone (`backend.detections.default_cov`, as if the sensors sent those). Rows with feedback are closed-loop
runs: additive only (beta = 0), multiplicative only (alpha = 0), and both (the main run).

Runs are live processes in real time (`demo.run_closed_loop`), or with `--sim-time` the same pipelines in one
process in simulated time (`lockstep.run_lockstep`): deterministic, and fair on a machine that cannot keep
every sensor at the frame rate (the live report warns when the sensors fell behind).
"""
import json
import os
import tempfile
import time
from dataclasses import replace
from typing import Callable, Dict, List, Optional

import numpy as np
from edgepose.backend.detections import Recording, default_cov
from edgepose.backend.evaluate import _json_ready, evaluate_scene
from edgepose.backend.jsonl import JsonlWriter
from edgepose.backend.pipeline import Pipeline
from edgepose.backend.progress import Progress
from edgepose.backend.replay import replay
from edgepose.proto.wire import decode_frame2d, decode_skeletons3d

from .demo import (
    DemoError,
    LoopOptions,
    RunRecord,
    SceneSpec,
    check_scene,
    frame_index,
    ground_truth,
    run_closed_loop,
    spec_dict,
)
from .demo_report import CLASSES, run_figures
from .lockstep import run_lockstep

WARMUP_S = 1.0
CLOCKS = {"wall": "live processes on loopback in real time",
          "sim": "one process in simulated time (--sim-time: deterministic, delays modelled)"}


class _Progress:
    """One progress report over all runs of the command (`backend.progress.Progress`: a bar on a terminal,
    periodic lines with the time left elsewhere), in thousandths of the whole."""

    def __init__(self, runs: int):
        self.runs, self.done = runs, 0
        self._progress = Progress("demo")

    def start(self, label: str) -> Callable[[float], None]:
        self._progress.label = "demo (%s)" % label
        return self.update

    def update(self, fraction: float) -> None:
        self._progress(int(1000 * (self.done + min(max(fraction, 0.0), 1.0)) / self.runs), 1000)

    def finish_run(self) -> None:
        self.done += 1


def replayed(record: RunRecord, scene, nets, *, skeleton_model: bool = True, isotropic: bool = False) -> Dict:
    """MPJPE per class of the run's recorded Frame2D replayed offline through the backend without feedback."""
    spec = record.spec
    frames: List[Dict] = [dict() for _ in range(len(scene.joints))]
    for _, payload in record.frames:
        frame = decode_frame2d(payload)
        k = int(frame_index(frame.capture_ns, record.start_ns, spec.fps))
        if 0 <= k < len(frames):
            persons = frame.persons
            if isotropic:
                persons = persons._replace(cov=default_cov(persons.conf))
            frames[k][frame.sensor_id] = persons
    pipeline = Pipeline([net.camera for net in nets], skeleton_model=skeleton_model, feedback=False)
    first = int(round(WARMUP_S * spec.fps))
    poses = {}
    for k, result in replay(Recording(frames, {}), pipeline, fps=spec.fps, feedback=False):
        sk = result.skeletons
        if k >= first and len(sk.ids):
            poses[k] = np.where(sk.conf[..., None] > 0, sk.joints, np.nan)
    if not poses:
        return {c: float("nan") for c in CLASSES}
    return evaluate_scene(poses, scene.joints)["mpjpe_mm"]


# When the demo says something went wrong (report, JSON and stderr).
BEHIND_REAL_TIME = 0.8         # sensors sending fewer than this share of the scene's frames
RECALL_COLLAPSE = 0.9          # 3D recall below this
WORSE_MM = 1.0                 # a joint class whose MPJPE rises by more than this with feedback


def verdict(report: Dict[str, object]) -> Dict[str, object]:
    """Feedback minus no feedback per class (MPJPE mm, JDR points), whether feedback helped, whether the
    comparison was fair (no run's sensors fell behind real time), and the warnings."""
    runs, fps = report["runs"], report["settings"]["fps"]
    fb, nofb = runs["feedback"], runs["no_feedback"]
    mpjpe = {c: _difference(fb["mpjpe_mm"].get(c), nofb["mpjpe_mm"].get(c)) for c in CLASSES}
    jdr = {c: _difference(fb["jdr_2d"].get(c), nofb["jdr_2d"].get(c), 100.0) for c in CLASSES}
    warnings = []
    behind = [run["sensor_fps"] < BEHIND_REAL_TIME * fps for run in (fb, nofb)]
    for name, run, late in (("with feedback", fb, behind[0]), ("without feedback", nofb, behind[1])):
        if late:
            warnings.append("sensors fell behind real time %s: %.1f fps of %.0f (the machine is too busy or the "
                            "scene too large for it; the figures are not the method's: rerun with --sim-time, "
                            "or fewer --fps)" % (name, run["sensor_fps"], fps))
        if run["recall"] is None or run["recall"] < RECALL_COLLAPSE:
            warnings.append("3D recall collapsed %s: %s %% of the persons found" % (name, _fmt(run["recall"], 100)))
    worse = [c for c in CLASSES if mpjpe[c] is not None and mpjpe[c] > WORSE_MM]
    if worse:
        warnings.append("feedback made the 3D error worse for %s (%s mm)"
                        % (", ".join(worse), ", ".join("%+.1f" % mpjpe[c] for c in worse)))
    helped = mpjpe["average"] is not None and mpjpe["average"] < 0
    text = "feedback %s the 3D error (%s mm on average)" % ("lowered" if helped else "did not lower",
                                                           _fmt(mpjpe["average"]))
    if any(behind):
        text += "; not a fair comparison: the sensors fell behind real time (rerun with --sim-time)"
    return {"mpjpe_mm_difference": mpjpe, "jdr_points_difference": jdr, "feedback_helped": helped,
            "fair": not any(behind), "text": text, "warnings": warnings}


def _difference(with_fb, without_fb, scale: float = 1.0):
    if with_fb is None or without_fb is None or not np.isfinite(with_fb) or not np.isfinite(without_fb):
        return None
    return scale * (with_fb - without_fb)


def save_runs(records: Dict[str, RunRecord], scene, out_dir: str) -> List[str]:
    """Each run's published skeletons as JSON lines (frame = scene frame) and the ground truth, for
    `edgepose eval POSES --sim-gt ground_truth.npz`."""
    paths = [os.path.join(out_dir, "ground_truth.npz")]
    scene.save(paths[0])
    for name in ("feedback", "no_feedback"):
        record = records[name]
        path = os.path.join(out_dir, "poses_%s.jsonl" % name)
        writer = JsonlWriter(path)
        for _, payload in record.skeletons:
            skeletons = decode_skeletons3d(payload)
            k = int(frame_index(skeletons.time_ns, record.start_ns, record.spec.fps))
            writer.write(skeletons, frame=k, t=k / record.spec.fps)
        writer.close()
        paths.append(path)
    return paths


def run_demo(spec: SceneSpec, options: LoopOptions, workdir: str, ablation: bool = False,
             progress: Optional[_Progress] = None, save_to: Optional[str] = None,
             sim_time: bool = False) -> Dict[str, object]:
    """Both closed-loop runs (and the ablation's), evaluated against the ground truth; the report dict. The
    runs are live processes, or with `sim_time` one process in simulated time (`lockstep.run_lockstep`). With
    `save_to`, the runs' poses and the ground truth are written there (`save_runs`)."""
    run = run_lockstep if sim_time else run_closed_loop
    progress = progress or _Progress(4 if ablation else 2)
    scene, nets = ground_truth(spec)
    started = time.monotonic()
    records: Dict[str, RunRecord] = {}
    plans = [("feedback", options), ("no_feedback", replace(options, feedback=False))]
    if ablation:
        plans += [("feedback_add", replace(options, beta=0.0)), ("feedback_mult", replace(options, alpha=0.0))]
    for name, run_options in plans:
        records[name] = run(spec, run_options, os.path.join(workdir, name),
                            progress=progress.start(name.replace("_", " ")))
        progress.finish_run()
    runs = {name: run_figures(records[name], scene, nets, WARMUP_S) for name in ("feedback", "no_feedback")}
    report = {"settings": dict(spec_dict(spec, options), warmup_s=WARMUP_S, clock="sim" if sim_time else "wall"),
              "runs": runs,
              "wall_s": time.monotonic() - started}
    if save_to is not None:
        report["saved"] = save_runs(records, scene, save_to)
    if ablation:
        base = records["no_feedback"]
        rows = [("w/o model, w/o fb", False, False, False, False, "replay", replayed(base, scene, nets, skeleton_model=False)),
                ("w/o hm cov, w/o fb", True, False, False, False, "replay", replayed(base, scene, nets, isotropic=True)),
                ("w/o fb", True, True, False, False, "replay", replayed(base, scene, nets)),
                ("w/o fb (live)", True, True, False, False, "live", runs["no_feedback"]["mpjpe_mm"]),
                ("w fb (add)", True, True, True, False, "live",
                 run_figures(records["feedback_add"], scene, nets, WARMUP_S)["mpjpe_mm"]),
                ("w fb (mult)", True, True, False, True, "live",
                 run_figures(records["feedback_mult"], scene, nets, WARMUP_S)["mpjpe_mm"]),
                ("w fb", True, True, True, True, "live", runs["feedback"]["mpjpe_mm"])]
        report["ablation"] = [{"name": n, "skeleton_model": m, "heatmap_cov": c, "add_feedback": a,
                               "mult_feedback": b, "source": s, "mpjpe_mm": e} for n, m, c, a, b, s, e in rows]
        report["wall_s"] = time.monotonic() - started
    report = _json_ready(report)
    report["verdict"] = verdict(report)
    return report


def _fmt(value, scale: float = 1.0) -> str:
    return "-" if value is None else "%.1f" % (scale * value)


def table(report: Dict[str, object]) -> str:
    """The main table (2D JDR and 3D MPJPE per class, with and without feedback) and the wire figures."""
    runs = report["runs"]
    lines = ["%-22s" % "" + "".join("%10s" % c for c in CLASSES)]
    difference = report["verdict"]
    for key, label, scale, change in (("jdr_2d", "2D JDR (%)", 100.0, "jdr_points_difference"),
                                      ("mpjpe_mm", "3D MPJPE (mm)", 1.0, "mpjpe_mm_difference")):
        for run, name in (("no_feedback", "w/o fb"), ("feedback", "w fb")):
            lines.append("%-22s" % ("%s %s" % (label, name))
                         + "".join("%10s" % _fmt(runs[run][key].get(c), scale) for c in CLASSES))
        lines.append("%-22s" % ("%s difference" % label.split(" (")[0])
                     + "".join("%10s" % _signed(difference[change][c]) for c in CLASSES))
    fb, nofb = runs["feedback"], runs["no_feedback"]
    lat = fb["latency_ms"]["capture_to_feedback"]
    lines += ["",
              "recall (3D persons found): w/o fb %s %%, w fb %s %%" % (_fmt(nofb["recall"], 100), _fmt(fb["recall"], 100)),
              "latency capture -> feedback received: median %s ms, p90 %s ms (%d messages)"
              % (_fmt(lat["median"]), _fmt(lat["p90"]), lat["count"]),
              "feedback used on %s %% of sent frames; sensor rate %s fps"
              % (_fmt(fb["feedback_used_fraction"], 100), _fmt(fb["sensor_fps"])),
              "wire: Frame2D %s B per person per s (w fb), %s (w/o fb); Feedback2D %s B per person per s"
              % (_fmt(fb["bytes_per_person_per_s"]["frame2d"], 1), _fmt(nofb["bytes_per_person_per_s"]["frame2d"], 1),
                 _fmt(fb["bytes_per_person_per_s"]["feedback2d"], 1)),
              "", "verdict: %s" % difference["text"]]
    lines += ["WARNING: %s" % warning for warning in difference["warnings"]]
    return "\n".join(lines)


def _signed(value) -> str:
    return "-" if value is None else "%+.1f" % value


def ablation_table(report: Dict[str, object]) -> str:
    """Paper Table V as markdown: MPJPE (mm) average and wrists/ankles per configuration."""
    tick = lambda flag: "x" if flag else "-"  # noqa: E731
    lines = ["| configuration | MPJPE avg | wrists | ankles | skeleton model | hm cov | add. fb | mult. fb | source |",
             "|---|---|---|---|---|---|---|---|---|"]
    for row in report["ablation"]:
        e = row["mpjpe_mm"]
        lines.append("| %s | %s | %s | %s | %s | %s | %s | %s | %s |" % (
            row["name"], _fmt(e["average"]), _fmt(e["wrists"]), _fmt(e["ankles"]), tick(row["skeleton_model"]),
            tick(row["heatmap_cov"]), tick(row["add_feedback"]), tick(row["mult_feedback"]), row["source"]))
    return "\n".join(lines)


def markdown(report: Dict[str, object], command: str, plots: List[str]) -> str:
    s = report["settings"]
    parts = ["# edgepose demo report", "",
             "Command: `%s`" % command, "",
             "Rig %s, %d persons, %.0f s at %.0f fps per run, seed %d, gains alpha %.3f beta %.3f; the first %.1f s "
             "of each run are not scored; %s. Wall time %.0f s." % (
                 s["rig"], s["persons"], s["seconds"], s["fps"], s["seed"], s["alpha"], s["beta"], s["warmup_s"],
                 CLOCKS[s["clock"]], report["wall_s"]),
             "", "```", table(report), "```", ""]
    if "ablation" in report:
        parts += ["## Ablation (paper Table V)", "", ablation_table(report), ""]
    parts += ["![%s](%s)" % (os.path.basename(p), os.path.basename(p)) for p in plots]
    return "\n".join(parts) + "\n"


def check_output_folder(out_dir: str) -> None:
    """Make `out_dir` and prove it writable, or raise DemoError naming it."""
    try:
        os.makedirs(out_dir, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out_dir, prefix=".write-test-"):
            pass
    except OSError as error:
        raise DemoError("--out %s: cannot write there (%s): pick a writable folder" % (out_dir, error.strerror or error))


def write_report(report: Dict[str, object], out_dir: str, command: str) -> List[str]:
    """report.json, report.md and the plots in `out_dir`; returns the paths written."""
    from .demo_plots import write_plots

    os.makedirs(out_dir, exist_ok=True)
    plots = write_plots(report["runs"], out_dir)
    paths = [os.path.join(out_dir, "report.json"), os.path.join(out_dir, "report.md")]
    with open(paths[0], "w", encoding="utf-8") as handle:
        json.dump(dict(report, command=command), handle, indent=1)
    with open(paths[1], "w", encoding="utf-8") as handle:
        handle.write(markdown(report, command, plots))
    return paths + plots


def demo(spec: SceneSpec, options: LoopOptions, out_dir: str, ablation: bool, command: str,
         sim_time: bool = False) -> Dict[str, object]:
    """Run everything in a temporary folder (configs, calibration, logs) and write the report, the poses and
    the ground truth to `out_dir` (checked first: a folder that cannot be written fails before any run)."""
    check_scene(spec)
    check_output_folder(out_dir)
    with tempfile.TemporaryDirectory(prefix="edgepose-demo-") as workdir:
        report = run_demo(spec, options, workdir, ablation=ablation, save_to=out_dir, sim_time=sim_time)
    report["files"] = write_report(report, out_dir, command)
    return report
