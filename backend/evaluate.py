"""Offline evaluation of 3D pose outputs (replay or demo JSON lines) against a ground truth.

The JSON-lines file has one object per frame: ``{"frame": int, "t": seconds, "persons": [{"id": int,
"joints": [[x, y, z] or null] * 17, "cov": [...]}]}`` with joints in metres. Two ground truths:
- a simulator scene (``edgepose.sim.scene.Scene.save`` .npz, COCO-17): persons are matched per frame by
  Hungarian assignment on the mean joint distance (gate `match_m`); MPJPE per joint class over matched
  persons, recall = matched / present ground-truth persons, and PCP with both sides in the 14-joint layout;
- Campus/Shelf ``actorsGT.mat``: the PCP protocol of ``edgepose.backend.metrics.pcp`` on the chosen frames.
"""
import json
import logging
from typing import Dict, Iterable, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np
from edgepose.proto.joints import NUM_JOINTS

from .metrics import by_class, coco17_to_shelf14, detected, identity_switches, match_persons, mpjpe, nees, pcp

LOG = logging.getLogger(__name__)

# Index of each entry of a full 3x3 covariance in the packed (xx, xy, xz, yy, yz, zz) layout.
_PACKED_TO_FULL = np.array([[0, 1, 2], [1, 3, 4], [2, 4, 5]])


class EvaluationError(ValueError):
    """An input of the evaluation is malformed; the message names the file, the line and the fix."""


class FramePoses(NamedTuple):
    """One frame of a poses file: person ids (M,) (-1 where a person has none), joints (M, 17, 3) metres and
    covariances (M, 17, 6) m^2 (xx, xy, xz, yy, yz, zz), NaN where null or absent."""

    ids: np.ndarray
    joints: np.ndarray
    cov: np.ndarray
    t: Optional[float] = None   # the object's time "t" in seconds, when it has one


def _points(person: dict, key: str, size: int, where: str, what: str) -> np.ndarray:
    """person[key] as (17, size) floats, NaN for null entries; an absent or empty list is all NaN."""
    values = person.get(key) or []
    out = np.full((NUM_JOINTS, size), np.nan)
    if not isinstance(values, list) or values and len(values) != NUM_JOINTS:
        raise EvaluationError(f"{where}: '{key}' must be a list of {NUM_JOINTS} entries (COCO-17), got "
                              f"{len(values) if isinstance(values, list) else type(values).__name__}")
    for j, point in enumerate(values):
        if point is None:
            continue
        try:
            value = np.asarray(point, dtype=np.float64)
        except (TypeError, ValueError):
            value = np.zeros(0)
        if value.shape != (size,) or not np.all(np.isfinite(value)):
            raise EvaluationError(f"{where}: {key} {j} must be {what} or null, got {point!r}")
        out[j] = value
    return out


def _person(person, where: str) -> Tuple[int, np.ndarray, np.ndarray]:
    if not isinstance(person, dict) or not isinstance(person.get("joints"), list):
        raise EvaluationError(f"{where}: a person must be an object with a 'joints' list")
    if len(person["joints"]) != NUM_JOINTS:
        raise EvaluationError(f"{where}: 'joints' has {len(person['joints'])} entries, expected {NUM_JOINTS} "
                              "(COCO-17)")
    pid = person.get("id")
    return (pid if isinstance(pid, int) and pid >= 0 else -1,
            _points(person, "joints", 3, where, "[x, y, z] (finite metres)"),
            _points(person, "cov", 6, where, "[xx, xy, xz, yy, yz, zz] (finite m^2)"))


def read_frames_jsonl(path: str, fps: Optional[float] = None) -> Dict[int, FramePoses]:
    """Poses, ids and covariances per frame index. With `fps`, the index is round(t x fps) from each object's
    time "t" (for outputs that count frame sets, not capture frames)."""
    frames = {}  # type: Dict[int, FramePoses]
    lines_of = {}  # type: Dict[int, int]
    try:
        lines = open(path, encoding="utf-8").read().splitlines()
    except OSError as exc:
        raise EvaluationError(f"cannot read poses {path}: {exc.strerror}: pass a replay or demo JSONL") from None
    except UnicodeDecodeError as exc:
        raise EvaluationError(f"cannot read poses {path}: not UTF-8 text (byte {exc.start}): pass a replay or "
                              "demo JSONL") from None
    collided = 0
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        where = f"{path}:{number}"
        try:
            record = json.loads(line)
        except json.JSONDecodeError as exc:
            raise EvaluationError(f"{where}: not JSON ({exc.msg})") from None
        if not isinstance(record, dict) or not isinstance(record.get("frame"), int) \
                or not isinstance(record.get("persons"), list):
            raise EvaluationError(f"{where}: expected an object with an integer 'frame' and a 'persons' list")
        if fps is not None and not _is_time(record.get("t")):
            raise EvaluationError(f"{where}: frames by time need a finite number 't' (seconds), got {record.get('t')!r}")
        persons = [_person(p, where) for p in record["persons"]]
        frame = record["frame"] if fps is None else int(round(record["t"] * fps))
        t = record.get("t")
        if frame in lines_of:
            if fps is None:
                raise EvaluationError(f"{where}: frame {frame} again (first on line {lines_of[frame]}): keep one "
                                      "object per frame")
            # By time a late frame set may round onto its predecessor's frame: the one nearer the frame's time stays.
            collided += 1
            if abs(frames[frame].t - frame / fps) <= abs(t - frame / fps):
                continue
        lines_of[frame] = number
        frames[frame] = FramePoses(np.array([p[0] for p in persons], dtype=np.int64),
                                   np.stack([p[1] for p in persons]) if persons else np.zeros((0, NUM_JOINTS, 3)),
                                   np.stack([p[2] for p in persons]) if persons else np.zeros((0, NUM_JOINTS, 6)),
                                   float(t) if isinstance(t, (int, float)) and not isinstance(t, bool) else None)
    if not frames:
        raise EvaluationError(f"{path}: no frames: is it the output of replay or demo?")
    if collided:
        LOG.warning("%s: %d frame set(s) rounded onto a frame another set had (by time at %g fps): each such frame "
                    "keeps the set nearest its time", path, collided, fps)
    return frames


def _is_time(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and abs(value) < float("inf")


def read_poses_jsonl(path: str, fps: Optional[float] = None) -> Dict[int, np.ndarray]:
    """Poses per frame index: {frame: (M, 17, 3) metres, NaN for null joints} (see ``read_frames_jsonl``)."""
    return {f: poses.joints for f, poses in read_frames_jsonl(path, fps).items()}


def _json_ready(value):
    """Lists, dicts and floats with NaN as None (JSON has no NaN)."""
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def _summary(pcp_result) -> Dict[str, object]:
    return {"per_actor": pcp_result.per_actor.tolist(), "average": pcp_result.average,
            "per_group": {k: v.tolist() for k, v in pcp_result.per_group.items()},
            "frames_per_actor": pcp_result.frames.tolist()}


def evaluate_scene(poses: Dict[int, np.ndarray], gt_joints: np.ndarray, match_m: float = 0.5,
                   actors: Sequence[int] = (0, 1, 2), ids: Optional[Dict[int, np.ndarray]] = None,
                   cov: Optional[Dict[int, np.ndarray]] = None) -> Dict[str, object]:
    """Metrics of poses against simulator ground truth joints (T, P, 17, 3) on the frames present in both,
    as a JSON-ready dict (NaN as None): MPJPE, recall, false positives per frame (predicted persons matched
    to no ground-truth person within `match_m`), PCP; with `ids` (frame -> (M,) person ids) the identity
    switches, with `cov` (frame -> (M, 17, 6) m^2) the NEES of the covariances (``metrics.nees``)."""
    frames = sorted(f for f in poses if 0 <= f < len(gt_joints))
    if not frames:
        raise EvaluationError(f"no frame of the poses lies within the ground truth's {len(gt_joints)} frames: "
                              "is it the ground truth of this run?")
    matched_pred, matched_gt, matched_cov, assignments = [], [], [], []
    present = unmatched = 0
    for f in frames:
        pairs = match_persons(poses[f], gt_joints[f], max_distance=match_m)
        present += len(gt_joints[f])
        unmatched += len(poses[f]) - len(pairs)
        matched_gt += [gt_joints[f][g] for g, _ in pairs]
        matched_pred += [poses[f][m] for _, m in pairs]
        if cov is not None:
            matched_cov += [cov[f][m] for _, m in pairs]
        if ids is not None:
            assignments.append({g: int(ids[f][m]) for g, m in pairs})
    pred, gt = (np.array(a).reshape(-1, NUM_JOINTS, 3) for a in (matched_pred, matched_gt))
    errors_mm = {k: 1000.0 * v for k, v in mpjpe(pred, gt).items()}
    gt14 = np.moveaxis(coco17_to_shelf14(gt_joints[frames], "campus"), 0, 1)  # (P, F, 14, 3)
    result = pcp([coco17_to_shelf14(poses[f], "campus") for f in frames], gt14, actors=actors)
    out = {"ground_truth": "scene", "frames": len(frames), "recall": len(matched_gt) / max(present, 1),
           "false_positives_per_frame": unmatched / len(frames), "mpjpe_mm": errors_mm, "pcp": _summary(result)}
    if ids is not None:
        out["identity_switches"] = identity_switches(assignments)
    if cov is not None:
        packed = np.array(matched_cov).reshape(-1, NUM_JOINTS, 6)
        out["nees"] = nees(pred - gt, packed[..., _PACKED_TO_FULL])
        out["nees_joints"] = int((np.isfinite(pred - gt).all(-1) & np.isfinite(packed).all(-1)).sum())
    return _json_ready(out)


def evaluate_actors(poses: Dict[int, np.ndarray], actors_gt: np.ndarray, dataset: str = "shelf",
                    frame_ranges: Optional[List[Tuple[int, int]]] = None, frame_offset: int = 0,
                    actors: Sequence[int] = (0, 1, 2)) -> Dict[str, object]:
    """PCP of poses against actorsGT (A, F, 14, 3) on the ground-truth frames in `frame_ranges` (inclusive
    (first, last) pairs; default every frame with an actor); pose frame f is ground-truth frame f + offset.
    A chosen frame without a poses entry has no predictions (every present actor's parts are wrong)."""
    F = actors_gt.shape[1]
    if frame_ranges:
        outside = [(a, b) for a, b in frame_ranges if a < 0 or b >= F]   # before listing a range's frames
        if outside:
            raise EvaluationError(f"frames {outside[0][0]}..{outside[0][1]} are not all within the ground truth's "
                                  f"{F} frames (0..{F - 1}): fix --frames")
        chosen = sorted({f for a, b in frame_ranges for f in range(a, b + 1)})
    else:
        chosen = [f for f in range(F) if np.isfinite(actors_gt[:, f]).all(axis=(1, 2)).any()]
    empty = np.zeros((0, NUM_JOINTS, 3))
    predictions = [coco17_to_shelf14(poses.get(f - frame_offset, empty), dataset) for f in chosen]
    result = pcp(predictions, actors_gt[:, chosen], actors=actors)
    missing = sum(1 for f in chosen if f - frame_offset not in poses)
    return _json_ready({"ground_truth": "actors", "dataset": dataset, "frames": len(chosen),
                        "frames_without_poses": missing, "pcp": _summary(result)})



def jdr_of_detections(samples: Iterable[Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
                      gate_heads: float = 2.0, factor: float = 0.5) -> Dict[str, object]:
    """JDR per joint class over many (frame, camera) samples of 2D detections against the ground truth.

    Each sample is (joints (M, 17, 2), conf (M, 17), gt pixels (G, 17, 2), gt valid (G, 17), gt head size
    (G,) px). Detections are matched one-to-one to ground-truth persons on the mean distance of their
    confident joints, gated at `gate_heads` x the largest head size of the sample; the joints of an unmatched
    ground-truth person count as not detected. Returns the JDR dict plus "persons" and "matched" counts."""
    hits, valid = [], []
    persons = matched = 0
    for joints, conf, gt, gt_valid, head in samples:
        joints = np.where(np.asarray(conf)[..., None] > 0, joints, np.nan)
        gt_masked = np.where(np.asarray(gt_valid)[..., None], gt, np.nan)
        pairs = match_persons(joints, gt_masked, max_distance=gate_heads * float(np.max(head, initial=0.0)))
        found = np.full(np.shape(gt)[:2], False)
        for g, m in pairs:
            found[g] = detected(joints[m], gt[g], head[g], factor=factor)
        hits.append(found)
        valid.append(np.asarray(gt_valid, dtype=bool))
        persons += len(gt)
        matched += len(pairs)
    if not hits:
        raise EvaluationError("no samples to compute the JDR of")
    rates = by_class(np.concatenate(hits).astype(np.float64), np.concatenate(valid))
    return _json_ready(dict(rates, persons=persons, matched=matched))
