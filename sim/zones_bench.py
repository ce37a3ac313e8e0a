"""`edgepose bench zones`: the zoned site end to end, as it would run, on loopback.

Simulated detections of persons walking the 8 x 48 m corridor rig (``sim.rigs``) -> ``backend.zones.split_zones`` and
the split's files -> one `edgepose backend run` process per zone and one `edgepose zones merge` process -> the
detections played to the zone backends in real time as Frame2D (``backend.zone_player``; border cameras to both of
their zones) -> the merged output and the zones' own outputs against the ground truth (``backend.zones_metrics``).
"""
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from typing import Any, Dict, List

import numpy as np
from edgepose.backend.detections import load_openpose
from edgepose.backend.evaluate import FramePoses, read_frames_jsonl
from edgepose.backend.noise_model import noise_model_from_config
from edgepose.backend.overlap import camera_overlap
from edgepose.backend.progress import Progress
from edgepose.backend.zone_configs import PORTS_PER_ZONE, write_split
from edgepose.backend.zone_player import play
from edgepose.backend.zones import severed_overlap, split_zones
from edgepose.backend.zones_metrics import border_crossings, handover_report, hip_centres, zone_of_points
from edgepose.proto import yaml_text
from edgepose.proto.camera import CameraRig
from edgepose.proto.config import parse_backend_config
from edgepose.proto.security import PLAIN, SocketSecurity

from .detection_model import DetectionErrors, simulate_detections
from .recording import LAYOUT, write_recording
from .rigs import make_rig
from .scene import simulate

READY_TIMEOUT_S = 600.0   # a cold numba cache compiles the backend's kernels first (about a minute each process)
DRAIN_S = 1.5             # after the last frame: the backends' last sets reach the merger
DWELL_S = 0.5             # a zone change that holds this long is a border crossing
VOLUME_MARGIN_M = 0.8     # persons' joints reach this far past the hip centres' area
VOLUME_HEIGHT_M = 2.2


def _free_port_block(count: int) -> int:
    """A first port of `count` consecutive free loopback ports."""
    for base in range(20000 + (os.getpid() % 400) * 50, 60000, 50):
        sockets = []
        try:
            for port in range(base, base + count):
                s = socket.socket()
                sockets.append(s)
                s.bind(("127.0.0.1", port))
            return base
        except OSError:
            continue
        finally:
            for s in sockets:
                s.close()
    raise RuntimeError("no block of %d free loopback ports from 20000 on" % count)


def _start(args: List[str], log_path: str) -> subprocess.Popen:
    with open(log_path, "w") as log:
        return subprocess.Popen([sys.executable, "-m", "edgepose.cli", "--log-level", "INFO"] + args,
                                stdout=subprocess.PIPE, stderr=log, text=True)


def _wait_ready(process: subprocess.Popen, log_path: str, marker: str) -> None:
    deadline = time.monotonic() + READY_TIMEOUT_S
    while time.monotonic() < deadline:
        with open(log_path) as log:
            text = log.read()
        if marker in text:
            return
        if process.poll() is not None:
            raise RuntimeError(f"{' '.join(process.args[3:])} exited with {process.returncode} before it was "
                               f"ready; its log ({log_path}) ends: {text[-800:]}")
        time.sleep(0.2)
    raise RuntimeError(f"{' '.join(process.args[3:])} not ready after {READY_TIMEOUT_S:g} s (see {log_path})")


def _stop(process: subprocess.Popen) -> str:
    """SIGTERM, then the process's stdout (its --json summary)."""
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
    try:
        out, _ = process.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        process.kill()
        out, _ = process.communicate()
    return out


def _by_frame(path: str, start_ns: int, period_ns: int, id_offset: int = 0) -> Dict[int, FramePoses]:
    """A JSONL output keyed by the player's frame index (from each set's time), ids offset."""
    if not os.path.exists(path) or not os.path.getsize(path):
        return {}
    frames = {}
    for poses in read_frames_jsonl(path).values():
        frame = int(round((poses.t * 1e9 - start_ns) / period_ns))
        frames[frame] = poses._replace(ids=poses.ids + id_offset)
    return frames


def _union(outputs: List[Dict[int, FramePoses]]) -> Dict[int, FramePoses]:
    """The zones' outputs taken together per frame (what consumers would see without a merger)."""
    frames: Dict[int, FramePoses] = {}
    for output in outputs:
        for f, poses in output.items():
            if f in frames:
                old = frames[f]
                poses = FramePoses(np.concatenate([old.ids, poses.ids]), np.concatenate([old.joints, poses.joints]),
                                   np.concatenate([old.cov, poses.cov]), old.t)
            frames[f] = poses
    return frames


def _rewrite(path: str, **sections: Dict[str, Any]) -> None:
    with open(path, encoding="utf-8") as handle:
        config = yaml_text.load(handle.read())
    for key, values in sections.items():
        config.setdefault(key, {}).update(values)
    with open(path, "w") as handle:
        yaml_text.dump(config, handle, default_flow_style=False)


def _replay_zones(out: str, split_dir: str, manifest: Dict[str, Any], recording_dir: str, fps: float) -> List[str]:
    """Each zone by `edgepose replay` over its cameras' detections (a folder of links to them), all at once;
    returns the outputs."""
    runs, outputs = [], []
    for zone in manifest["zones"]:
        folder = os.path.join(split_dir, zone["name"])
        pose = os.path.join(folder, "pose")
        os.makedirs(pose, exist_ok=True)
        for camera in zone["cameras"]:
            os.symlink(os.path.join(recording_dir, "pose", camera + "_json"), os.path.join(pose, camera + "_json"))
        outputs.append(os.path.join(folder, "replay.jsonl"))
        runs.append(_start(["replay", "--calibration", os.path.join(folder, "calibration.toml"), "--openpose", pose,
                            "--layout", LAYOUT, "--fps", f"{fps:g}", "--config", os.path.join(folder, "backend.yaml"),
                            "--out", outputs[-1]], os.path.join(out, zone["name"] + "-replay.log")))
    for process, zone in zip(runs, manifest["zones"]):
        process.communicate()
        if process.returncode:
            raise RuntimeError(f"edgepose replay of {zone['name']} failed (see {out}/{zone['name']}-replay.log)")
    return outputs


def _merge_recorded(out: str, split_dir: str, outputs: List[str]) -> str:
    merged = os.path.join(split_dir, "merged-replay.jsonl")
    process = _start(["zones", "merge", "--config", os.path.join(split_dir, "merger.yaml"), "--recorded"] + outputs
                     + ["--out", merged], os.path.join(out, "merge-recorded.log"))
    process.communicate()
    if process.returncode:
        raise RuntimeError(f"edgepose zones merge --recorded failed (see {out}/merge-recorded.log)")
    return merged


def _live(out: str, split_dir: str, manifest: Dict[str, Any], split, rig, recording_dir: str, effective,
          fps: float) -> Dict[str, Any]:
    """One `edgepose backend run` per zone and `edgepose zones merge`, the detections played to them in real
    time; returns the player's clock, the merger's summary and the backends' counts."""
    for zone in manifest["zones"]:
        _rewrite(os.path.join(split_dir, zone["config"]), output={"jsonl": zone["name"] + ".jsonl"})
    _rewrite(os.path.join(split_dir, "merger.yaml"), output={"jsonl": "merged.jsonl"})
    backends = [_start(["backend", "run", "--config", os.path.join(split_dir, z["config"]), "--json"],
                       os.path.join(out, z["name"] + ".log")) for z in manifest["zones"]]
    merger = _start(["zones", "merge", "--config", os.path.join(split_dir, "merger.yaml"), "--json"],
                    os.path.join(out, "merger.log"))
    try:
        for process, zone in zip(backends, manifest["zones"]):
            _wait_ready(process, os.path.join(out, zone["name"] + ".log"), "frames on")
        _wait_ready(merger, os.path.join(out, "merger.log"), "merged skeletons on")
        recording = load_openpose(os.path.join(recording_dir, "pose"), LAYOUT, [c.name for c in rig.cameras],
                                  noise_model_from_config(effective))
        targets = {rig.cameras[c].name: [z for z, zone in enumerate(split) if c in zone.cameras]
                   for c in range(len(rig.cameras))}
        endpoints = [z["endpoints"]["frames"].replace("*", "127.0.0.1") for z in manifest["zones"]]
        clock = play(recording, {c.name: c.size for c in rig.cameras}, targets, endpoints, fps=fps,
                     socket_security=SocketSecurity(PLAIN), progress=Progress("bench zones"))
        time.sleep(DRAIN_S)
    finally:
        backend_out = [_stop(p) for p in backends]
        merger_out = _stop(merger)
    return {"player": clock, "merger": json.loads(merger_out.strip().splitlines()[-1]) if merger_out.strip() else {},
            "backends": [json.loads(o.strip().splitlines()[-1]) if o.strip() else None for o in backend_out]}


def run(*, zones: int, persons: int, seconds: float, fps: float, seed: int, out: str = None,
        live: bool = True) -> Dict[str, Any]:
    """The run's figures (see `format_result`); keeps its files in `out` when given."""
    if out is None:
        with tempfile.TemporaryDirectory(prefix="edgepose-bench-zones-") as folder:
            return run(zones=zones, persons=persons, seconds=seconds, fps=fps, seed=seed, out=folder, live=live)
    rig = make_rig("corridor")
    scene = simulate(rig.area, persons=persons, seconds=seconds, fps=fps, seed=seed)
    recording_dir = os.path.join(out, "recording")
    if os.path.exists(recording_dir):
        raise ValueError(f"--out {out}: already holds a bench run (recording/): remove it or choose another folder")
    errors = DetectionErrors()
    write_recording(recording_dir, rig.cameras, scene, simulate_detections(rig.cameras, scene, errors, seed=seed),
                    {"rig": rig.name, "persons": persons, "seconds": seconds, "fps": fps, "seed": seed,
                     "layout": LAYOUT, "errors": errors.to_dict()})
    x0, y0, x1, y1 = rig.area
    volume = [x0 - VOLUME_MARGIN_M, y0 - VOLUME_MARGIN_M, 0.0, x1 + VOLUME_MARGIN_M, y1 + VOLUME_MARGIN_M,
              VOLUME_HEIGHT_M]
    base = {"association": {"volume_m": volume}, "security": {"mode": "plain"}}
    effective = parse_backend_config(yaml_text.dump(base))
    association = effective["association"]
    split = split_zones(rig.cameras, zones, min_depth_m=association["min_depth_m"],
                        max_depth_m=association["max_depth_m"], volume_m=volume)
    overlap = camera_overlap(rig.cameras, association["min_depth_m"], association["max_depth_m"], volume)
    base_port = _free_port_block(PORTS_PER_ZONE * zones + 1)
    split_dir = os.path.join(out, "split")
    manifest = write_split(split_dir, list(rig.cameras), split, base, effective, base_port=base_port,
                           merger_port=base_port + PORTS_PER_ZONE * zones, hosts=["127.0.0.1"],
                           severed_pairs=severed_overlap(split, overlap))
    labels = zone_of_points(CameraRig(rig.cameras), split, hip_centres(scene.joints))
    crossings = border_crossings(labels, max(1, int(round(DWELL_S * fps))))
    period_ns = int(round(1e9 / fps))

    def report(merged_path: str, zone_paths: List[str], start_ns: int) -> Dict[str, Any]:
        own = _union([_by_frame(path, start_ns, period_ns, (i + 1) * 1_000_000) for i, path in enumerate(zone_paths)])
        return {"merged": handover_report(_by_frame(merged_path, start_ns, period_ns), scene.joints, crossings,
                                          fps=fps),
                "without_merger": handover_report(own, scene.joints, crossings, fps=fps)}

    started = time.perf_counter()
    replays = _replay_zones(out, split_dir, manifest, recording_dir, fps)
    result = {"rig": rig.name, "zones": zones, "persons": persons, "seconds": seconds, "fps": fps, "seed": seed,
              "cameras_per_zone": [len(z["cameras"]) for z in manifest["zones"]],
              "shared_per_zone": [len(z["shared"]) for z in manifest["zones"]],
              "severed_overlap_pairs": manifest["severed_overlap_pairs"],
              "replayed": report(_merge_recorded(out, split_dir, replays), replays, 0),
              "replay_wall_s": round(time.perf_counter() - started, 1), "out": out}
    if live:
        run_live = _live(out, split_dir, manifest, split, rig, recording_dir, effective, fps)
        zone_paths = [os.path.join(split_dir, z["name"], z["name"] + ".jsonl") for z in manifest["zones"]]
        result["live"] = dict(report(os.path.join(split_dir, "merged.jsonl"), zone_paths,
                                     run_live["player"]["start_ns"]), **run_live)
    result["load_average_1min"] = round(os.getloadavg()[0], 2)
    return result


def _number(value, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _report_lines(label: str, reports: Dict[str, Any]) -> List[str]:
    lines = []
    for key, who in (("merged", "merger"), ("without_merger", "zones alone")):
        r = reports[key]
        lines.append(f"{label} {who:>12s}: {r['crossings']} border crossings, identity changes {r['identity_changes']} "
                     f"({r['identity_changes_at_crossings']} at crossings: {_number(r['changes_per_100_crossings'])} "
                     f"per 100), duplicates {r['duplicates']} person-frames in {r['frames_with_duplicates']} of "
                     f"{r['frames']} frames, recall {_number(r['recall'], 3)}")
    return lines


def format_result(result: Dict[str, Any]) -> str:
    """The figures as a few lines of text."""
    lines = [f"{result['rig']} rig, {result['zones']} zones ({result['cameras_per_zone']} cameras, of them shared "
             f"{result['shared_per_zone']}; overlapping pairs in no zone {result['severed_overlap_pairs']}), "
             f"{result['persons']} persons, {result['seconds']:g} s at {result['fps']:g} fps, seed {result['seed']}; "
             f"load {result['load_average_1min']}"]
    lines += _report_lines("replayed", result["replayed"])
    live = result.get("live")
    if live:
        lines += _report_lines("live    ", live)
        m = live["merger"]
        if m:
            lines.append(f"merger added latency (zone message in -> merged set out): median "
                         f"{_number(m['added_latency_ms']['median'])} ms, p90 {_number(m['added_latency_ms']['p90'])} "
                         f"ms; merge step median {_number(m['merge_ms']['median'], 3)} ms, p90 "
                         f"{_number(m['merge_ms']['p90'], 3)} ms; {m['published']} sets, {m['incomplete_sets']} "
                         f"incomplete, {m['late']} late zone messages")
        p = live["player"]
        lines.append(f"player: {p['frames']} frames, behind on {p['frames_behind']}, {p['dropped']} dropped")
    return "\n".join(lines)
