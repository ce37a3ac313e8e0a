#!/usr/bin/env python3
"""Measure the error statistics of real multi-view 2D detections, for the defaults of sim/detection_model.py.

Pose2Sim demo (4 synchronised cameras, one person, OpenPose BODY_25B, `tools/fetch-pose2sim-demo.sh`): each
joint of each view is compared with the leave-one-out triangulation of the other views (confidence-weighted
DLT, the worst view dropped while its reprojection error exceeds --gate-px), so the residual is the view's own
error plus the (smaller) error of a three-view estimate. Printed: robust pixel sigma per confidence bin as a
fraction of the person's joint height in the image, the share of gross errors, left/right swaps, missing
joints, extra (false-positive) persons, the confidence distribution and the frame-to-frame correlation of the
errors. Shelf (HRNet, mmpose fixture): confidences, persons per view and their heights (no multi-view
association: three frames only).

The same analysis runs on a simulated recording of the same cameras (one person, the simulator's defaults),
so the two tables can be compared line by line:

    python tools/measure-detection-errors.py [--pose2sim .cache/pose2sim] [--shelf DIR]
    edgepose sim detections --calibration .cache/pose2sim/calibration/Calib_qualisys.toml \
        --area=-2.3,-1,0.5,1 --persons 1 --seconds 1.67 --fps 60 --out /tmp/p2s-sim
    python tools/measure-detection-errors.py --pose2sim /tmp/p2s-sim --shelf ""
"""
import argparse
import glob
import json
import os
import pickle

import numpy as np
from edgepose.proto.calibration import load_calibration
from edgepose.proto.joints import FLIP, JOINT_CLASSES, NUM_JOINTS

_LEFT = [i for i in range(NUM_JOINTS) if FLIP[i] > i]


def _views(root):
    folders = sorted(glob.glob(os.path.join(root, "pose", "*_json")))
    out = []
    for folder in folders:
        frames = []
        for path in sorted(glob.glob(os.path.join(folder, "*.json"))):
            people = json.load(open(path))["people"]
            kp = np.array([p["pose_keypoints_2d"] for p in people], dtype=np.float64)
            # BODY_25B and COCO-17 both start with the COCO-17 joints.
            frames.append(kp.reshape(len(people), -1, 3)[:, :NUM_JOINTS] if people else np.zeros((0, NUM_JOINTS, 3)))
        out.append(frames)
    return out


def _height(kp):
    present = kp[..., 2] > 0
    v = np.where(present, kp[..., 1], np.nan)
    return np.nanmax(v, axis=-1) - np.nanmin(v, axis=-1)


def _dlt(P, uv, w):
    """Weighted DLT of one point from views P (V, 3, 4), pixels uv (V, 2), weights (V,)."""
    rows = np.concatenate([uv[:, 0:1] * P[:, 2] - P[:, 0], uv[:, 1:2] * P[:, 2] - P[:, 1]]) * np.tile(w, 2)[:, None]
    X = np.linalg.svd(rows)[2][-1]
    return X[:3] / X[3]


def _project(P, X):
    x = P[..., :3].dot(X) + P[..., 3]
    return x[..., :2] / x[..., 2:3]


def _robust_point(P, uv, w, gate_px):
    keep = np.ones(len(P), bool)
    while True:
        X = _dlt(P[keep], uv[keep], w[keep])
        err = np.linalg.norm(_project(P, X) - uv, axis=-1)
        worst = np.argmax(np.where(keep, err, -1))
        if err[worst] <= gate_px or keep.sum() <= 2:
            return X, keep
        keep[worst] = False


def pose2sim(root, gate_px):
    found = glob.glob(os.path.join(root, "calibration", "*.toml")) + glob.glob(os.path.join(root, "calibration.toml"))
    cams = load_calibration(found[0])
    # Undistortion is negligible here (k1 ~ -7e-4): the residuals use the pinhole projection.
    P = np.stack([c.projection_matrix for c in cams])
    views = _views(root)
    T = min(len(v) for v in views)
    extra = sum(max(len(v[t]) - 1, 0) for v in views for t in range(T))
    extra_conf = [v[t][k][:, 2][v[t][k][:, 2] > 0].mean() for v in views for t in range(T)
                  for k in range(1, len(v[t]))] if extra else []
    main = np.zeros((T, len(cams), NUM_JOINTS, 3))
    for c, v in enumerate(views):
        for t in range(T):
            if len(v[t]):
                main[t, c] = v[t][np.argmax([(p[:, 2]).sum() for p in v[t]])]
    conf = main[..., 2]
    height = _height(main)  # (T, C)
    resid = np.full((T, len(cams), NUM_JOINTS, 2), np.nan)
    loo = np.full((T, len(cams), NUM_JOINTS, 3), np.nan)
    for t in range(T):
        for j in range(NUM_JOINTS):
            for c in range(len(cams)):
                others = [o for o in range(len(cams)) if o != c and conf[t, o, j] > 0.1]
                if len(others) < 2:
                    continue
                X, _ = _robust_point(P[others], main[t, others, j, :2], conf[t, others, j], gate_px)
                loo[t, c, j] = X
                if conf[t, c, j] > 0:
                    resid[t, c, j] = main[t, c, j, :2] - _project(P[c], X)
    r = np.linalg.norm(resid, axis=-1)
    rel = r / height[..., None]
    ok = np.isfinite(r)
    print(f"{root}: {len(cams)} cameras x {T} frames; person joint height "
          f"{np.nanmin(height):.0f}..{np.nanmax(height):.0f} px (median {np.nanmedian(height):.0f})")
    robust = lambda x: 1.4826 * np.median(np.abs(x - np.median(x)))  # noqa: E731
    comp = resid / height[..., None, None]
    gross = rel > 0.08
    print("conf bin   n    sigma/height (per axis, robust)   median |r| px   gross (>8 % of height)")
    for lo, hi in ((0.0, 0.3), (0.3, 0.5), (0.5, 0.7), (0.7, 0.85), (0.85, 1.01)):
        sel = ok & (conf >= lo) & (conf < hi)
        if sel.sum() < 10:
            continue
        s = robust(comp[sel & ~gross].ravel())
        print(f"{lo:.2f}-{hi:.2f} {sel.sum():5d}   {s:.4f}                              "
              f"{np.median(r[sel]):6.1f}          {gross[sel].mean():.3f}")
    print(f"gross errors: median size {np.median(rel[ok & gross]):.3f} x height, 90th percentile "
          f"{np.percentile(rel[ok & gross], 90):.3f}; share of all {gross[ok].mean():.3f}")
    print("per class: conf mean/sd, sigma/height, missing share")
    for name, js in [("face", (0, 1, 2, 3, 4))] + list(JOINT_CLASSES.items()):
        js = list(js)
        sel = ok[:, :, js] & ~gross[:, :, js]
        cj = conf[:, :, js]
        print(f"  {name:9s} conf {cj[cj > 0].mean():.2f}/{cj[cj > 0].std():.2f}  "
              f"sigma/h {robust(comp[:, :, js][sel].ravel()):.4f}  missing {(cj == 0).mean():.3f}")
    # Left/right swaps: a pair whose swapped assignment fits the other views' triangulation much better.
    swaps, pairs = 0, 0
    for left in _LEFT:
        right = FLIP[left]
        fine = np.isfinite(loo[..., left, 0]) & np.isfinite(loo[..., right, 0]) & (conf[..., left] > 0) & (
            conf[..., right] > 0)
        for t, c in zip(*np.nonzero(fine)):
            pl, pr = _project(P[c], loo[t, c, left]), _project(P[c], loo[t, c, right])
            ul, ur = main[t, c, left, :2], main[t, c, right, :2]
            kept = np.linalg.norm(ul - pl) + np.linalg.norm(ur - pr)
            swapped = np.linalg.norm(ul - pr) + np.linalg.norm(ur - pl)
            pairs += 1
            swaps += swapped < 0.5 * kept and kept > 0.05 * height[t, c]
    print(f"left/right swaps: {swaps} of {pairs} pair observations ({swaps / max(pairs, 1):.4f})")
    print(f"extra persons: {extra} in {T * len(cams)} view-frames ({extra / (T * len(cams)):.3f} per view-frame),"
          f" mean conf {np.mean(extra_conf) if extra_conf else float('nan'):.2f}")
    clean = np.where(ok & ~gross, comp[..., 0], np.nan)
    a, b = clean[1:], clean[:-1]
    both = np.isfinite(a) & np.isfinite(b)
    print(f"lag-1 correlation of the x error at 60 fps: {np.corrcoef(a[both], b[both])[0, 1]:.2f}; "
          f"lag-4 (15 fps): {_lag(clean, 4):.2f}; lag-2 (30 fps): {_lag(clean, 2):.2f}")


def _lag(x, k):
    a, b = x[k:], x[:-k]
    both = np.isfinite(a) & np.isfinite(b)
    return np.corrcoef(a[both], b[both])[0, 1]


def shelf(folder):
    with open(os.path.join(folder, "pred_shelf_maskrcnn_hrnet_coco.pkl"), "rb") as f:
        data = pickle.load(f)  # the project's own fixture (trusted)
    preds = [np.asarray(d["pred"]) for v in data.values() for d in v]
    counts = [len(v) for v in data.values()]
    conf = np.stack(preds)[..., 2]
    h = np.array([_height(p) for p in preds])
    print(f"Shelf (HRNet): {len(data)} view-frames, persons per view {np.mean(counts):.1f} "
          f"(min {min(counts)}, max {max(counts)}); joint heights {h.min():.0f}..{h.max():.0f} px")
    mean = conf.mean(axis=1)
    print("  person mean conf: " + " ".join(f"{m:.2f}" for m in np.sort(mean)))
    print(f"  joint conf mean {conf.mean():.2f}, share < 0.3: {(conf < 0.3).mean():.3f}, < 0.1: {(conf < 0.1).mean():.3f}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pose2sim", default=".cache/pose2sim",
                        help="a recording folder with pose/<camera>_json/*.json and calibration/*.toml or "
                             "calibration.toml (default the Pose2Sim demo)")
    parser.add_argument("--shelf", default=".cache/shelf-campus/shelf")
    parser.add_argument("--gate-px", type=float, default=40.0)
    args = parser.parse_args()
    pose2sim(args.pose2sim, args.gate_px)
    if os.path.isdir(args.shelf):
        shelf(args.shelf)


if __name__ == "__main__":
    main()
