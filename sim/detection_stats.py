"""Error statistics of 2D detections against the simulator's truth: what a recording's errors are, measured
from its files alone (detections matched to the projected truth), to compare with the configured rates and
with the real detections' figures in ``sim.detection_model``.
"""
from typing import Dict, List, Sequence

import numpy as np
from edgepose.proto.joints import FLIP, JOINT_INDEX, NUM_JOINTS
from scipy.optimize import linear_sum_assignment

from .detection_model import FACE, SWAP_GROUPS, person_size_px
from .scene import Scene
from .sensor_model import occlusions

CONF_BINS = (0.0, 0.3, 0.5, 0.7, 0.85, 1.01)
DEPTH_BINS_M = (0.0, 6.0, 9.0, 12.0, 16.0, 40.0)
_GROUP_JOINT = np.array([JOINT_INDEX[names[0]] for names in SWAP_GROUPS])
_BODY = np.setdiff1d(np.arange(NUM_JOINTS), FACE)


def _robust_sigma(x: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(x - np.median(x)))) if len(x) > 10 else float("nan")


def _match(gt: np.ndarray, seen: np.ndarray, size: np.ndarray, det: np.ndarray, gate: float) -> np.ndarray:
    """Scene person of each detection (n,), -1 if none: Hungarian on the median joint distance / size, the
    better of the detection as given and mirrored (a flipped person is still that person)."""
    match = np.full(len(det), -1)
    if not len(det) or not seen.any():
        return match
    present = det[:, :, 2] > 0
    costs = []
    for order in (np.arange(NUM_JOINTS), np.asarray(FLIP)):
        d = np.linalg.norm(det[None, :, order, :2] - gt[:, None], axis=-1) / size[:, None, None]
        both = seen[:, None] & present[None, :, order]
        d = np.sort(np.where(both, d, np.inf), axis=-1)
        count = both.sum(-1)
        median = np.take_along_axis(d, np.maximum(count - 1, 0)[..., None] // 2, axis=-1)[..., 0]
        costs.append(np.where(count >= 3, median, np.inf))
    cost = np.nan_to_num(np.minimum(*costs), nan=np.inf, posinf=1e6)
    rows, cols = linear_sum_assignment(cost)
    ok = cost[rows, cols] < gate
    match[cols[ok]] = rows[ok]
    return match


def measure(frames: List[Dict[str, np.ndarray]], cameras: Sequence, scene: Scene, gate: float = 0.25,
            min_joints_in_view: int = 8) -> dict:
    """Error statistics of detections `frames` (per frame, camera name -> keypoints (n, 17, 3)) of `scene`.

    Rates are over (view, frame) samples where the truth makes them possible: joint misses over matched
    persons' unhidden joints in the image, person misses over persons with `min_joints_in_view` joints in the
    image and 30 % unhidden, swaps over limb pairs more than 10 % of the person's size apart in the image."""
    T = min(len(frames), len(scene.joints))
    acc = {k: [] for k in ("z", "conf", "depth", "hidden", "metric", "miss_body", "miss_face", "miss_hidden",
                           "swap", "person_missed", "fp")}
    empty = np.zeros((0, NUM_JOINTS, 3))
    for camera in cameras:
        pixels, depth, hidden_self, hidden_other, _ = occlusions(camera, scene.joints[:T])
        size = person_size_px(camera, scene.joints[:T])
        in_view = camera.in_image(pixels) & (depth > 0.1)
        hidden = hidden_self | hidden_other
        detectable = (in_view.sum(-1) >= min_joints_in_view) & ((in_view & ~hidden_other).mean(-1) >= 0.3)
        dets, frame, person = [], [], []
        for t in range(T):
            det = np.asarray(frames[t].get(camera.name, empty), dtype=np.float64).reshape(-1, NUM_JOINTS, 3)
            match = _match(pixels[t], in_view[t], size[t], det, gate)
            acc["fp"].append(int((match < 0).sum()))
            acc["person_missed"] += [p not in match for p in np.nonzero(detectable[t])[0]]
            dets.append(det[match >= 0])
            frame += [t] * int((match >= 0).sum())
            person += list(match[match >= 0])
        d, t, p = np.concatenate(dets), np.array(frame, dtype=int), np.array(person, dtype=int)
        gt, conf, shown, hid, sz = pixels[t, p], d[..., 2], in_view[t, p], hidden[t, p], size[t, p][:, None]
        clear = shown & ~hid
        acc["miss_body"].append((conf[:, _BODY] == 0)[clear[:, _BODY]])
        acc["miss_face"].append((conf[:, FACE] == 0)[clear[:, FACE]])
        acc["miss_hidden"].append((conf == 0)[shown & hid])
        left, right = _GROUP_JOINT, np.asarray(FLIP)[_GROUP_JOINT]
        gap = lambda a, b: np.linalg.norm(a - b, axis=-1)  # noqa: E731
        usable = ((gap(gt[:, left], gt[:, right]) > 0.1 * sz) & (conf[:, left] > 0) & (conf[:, right] > 0)
                  & clear[:, left] & clear[:, right])
        kept = gap(d[:, left, :2], gt[:, left]) + gap(d[:, right, :2], gt[:, right])
        crossed = gap(d[:, left, :2], gt[:, right]) + gap(d[:, right, :2], gt[:, left])
        acc["swap"].append((crossed < kept)[usable])
        good = (conf > 0) & shown
        err = (d[..., :2] - gt)[good]
        acc["z"].append(err / np.broadcast_to(sz, good.shape)[good][:, None])
        acc["conf"].append(conf[good])
        acc["depth"].append(depth[t, p][good])
        acc["hidden"].append(hid[good])
        acc["metric"].append(np.linalg.norm(err, axis=-1) * depth[t, p][good] / camera.K[0, 0])
    acc = {k: np.concatenate(v) if k not in ("fp", "person_missed") else v for k, v in acc.items()}
    rel, conf, hid = acc["z"], acc["conf"], acc["hidden"]
    dist = np.linalg.norm(rel, axis=-1)
    gross = dist > 0.08
    by_conf = []
    for lo, hi in zip(CONF_BINS[:-1], CONF_BINS[1:]):
        sel = (conf >= lo) & (conf < hi) & ~hid
        by_conf.append({"conf": [lo, min(hi, 1.0)], "n": int(sel.sum()),
                        "sigma_rel": _robust_sigma(rel[sel & ~gross].ravel()),
                        "gross": float(gross[sel].mean()) if sel.any() else float("nan")})
    metric, depth = acc["metric"], acc["depth"]
    by_depth = []
    for lo, hi in zip(DEPTH_BINS_M[:-1], DEPTH_BINS_M[1:]):
        sel = (depth >= lo) & (depth < hi) & ~hid & ~gross
        if sel.sum() > 10:
            by_depth.append({"depth_m": [lo, hi], "n": int(sel.sum()),
                             "median_error_mm": float(1000.0 * np.median(metric[sel]))})
    mean = lambda x: float(np.mean(x)) if len(x) else float("nan")  # noqa: E731
    return {
        "view_frames": len(acc["fp"]),
        "false_positives_per_view_frame": mean(acc["fp"]),
        "person_miss_rate": mean(acc["person_missed"]),
        "joint_miss_rate": {"body": mean(acc["miss_body"]), "face": mean(acc["miss_face"]),
                            "hidden": mean(acc["miss_hidden"])},
        "swap_rate": mean(acc["swap"]),
        "hidden_share": mean(hid),
        "conf_mean": mean(conf),
        "by_conf": by_conf,
        "by_depth": by_depth,
    }
