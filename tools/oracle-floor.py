#!/usr/bin/env python3
"""Oracle floors of a simulated rig (``edgepose.sim.oracle``): MPJPE per joint class of estimators that know
the simulator's truth, beside the plain baseline's DLT and the backend's own per-frame triangulation on the
same detections (those of `edgepose sim detections --rig RIG --persons N --seconds S --fps F --seed K`),
all with ground-truth association. Columns: mm per class, the average over all 17 joints, and that over
the baseline's (the ratio `edgepose eval --baseline` reports, here without association errors).

"True bones" hold each person's true bone lengths to --bone-sigma-m (default 1 mm: the simulator's keypoints
are rigid; the backend allows real keypoints 1 cm, `skeleton_model.bone_sigma_m`).

usage: tools/oracle-floor.py --rig large_room --persons 6 --seed 0 [--seconds 10 --fps 30 --bone-sigma-m 0.001 --json]
"""
import argparse
import json

import numpy as np
from edgepose.backend.baseline import BaselineParams, depth_weighted_dlt
from edgepose.backend.metrics import by_class, joint_errors
from edgepose.backend.noise_model import default_noise_model, person_size_px
from edgepose.backend.pipeline import pipeline_from_config
from edgepose.proto.camera import CameraRig
from edgepose.proto.config import parse_backend_config
from edgepose.proto.joints import JOINT_CLASSES
from edgepose.sim.detection_model import DetectionErrors
from edgepose.sim.oracle import best_causal_filter, truth_views, with_true_bones, wls_points
from edgepose.sim.rigs import make_rig
from edgepose.sim.scene import simulate

FACE = list(range(5))  # nose, eyes, ears: in no class of `edgepose eval`, only in its average
CLASSES = list(JOINT_CLASSES) + ["face"]


def per_class(points: np.ndarray, truth: np.ndarray) -> dict:
    """MPJPE (mm) per joint class as `edgepose eval` gives it (`backend.metrics.by_class`), and of the face."""
    errors = 1e3 * joint_errors(points, truth)
    return dict(by_class(errors), face=float(np.nanmean(errors[..., FACE])))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rig", default="large_room")
    parser.add_argument("--persons", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--fps", type=float, default=30.0)
    parser.add_argument("--bone-sigma-m", type=float, default=1e-3,
                        help="how closely the true bone lengths are held, m (default 0.001)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if not args.bone_sigma_m > 0:
        parser.error(f"--bone-sigma-m {args.bone_sigma_m}: give a positive length in metres, e.g. 0.01")
    rig = make_rig(args.rig)
    scene = simulate(rig.area, persons=args.persons, seconds=args.seconds, fps=args.fps, seed=args.seed)
    views = truth_views(rig.cameras, scene, DetectionErrors(), args.seed)
    truth = scene.joints
    T, P, J, C = views.conf.shape
    size = person_size_px(np.moveaxis(views.uv, 3, 2).reshape(-1, J, 2),
                          np.moveaxis(views.conf > 0, 3, 2).reshape(-1, J)).reshape(T, P, 1, C)
    pipeline = pipeline_from_config(rig.cameras, parse_backend_config("{}"))
    robust = {"refinement": pipeline.refinement._replace(residual_scale=False), "outlier_px": pipeline.outlier_px}
    ours = default_noise_model().sigma_px(views.conf, size)
    inliers = np.where(views.outlier, 0.0, views.conf)
    base = BaselineParams()
    baseline = depth_weighted_dlt(CameraRig(rig.cameras), views.uv.reshape(-1, C, 2), views.conf.reshape(-1, C),
                                  np.broadcast_to(size, views.conf.shape).reshape(-1, C), min_conf=base.min_conf,
                                  outlier_fraction=base.outlier_fraction).points.reshape(T, P, J, 3)
    estimates = {
        "baseline DLT": (baseline, None),
        "ours: noise model, robust, no weak views": wls_points(
            rig.cameras, views.uv, views.conf, ours, min_conf=pipeline.min_conf,
            refinement=robust["refinement"]._replace(weak_min_conf=1.0), outlier_px=pipeline.outlier_px)[:2],
        "ours: noise model, robust": wls_points(rig.cameras, views.uv, views.conf, ours, min_conf=pipeline.min_conf,
                                                **robust)[:2],
        "true sigma, all views": wls_points(rig.cameras, views.uv, views.conf, views.sigma_px)[:2],
        "true sigma, robust": wls_points(rig.cameras, views.uv, views.conf, views.sigma_px, **robust)[:2],
        "true sigma, outliers removed": wls_points(rig.cameras, views.uv, inliers, views.sigma_px)[:2],
    }
    rows = {}
    for name, (points, cov) in estimates.items():
        rows[name] = per_class(points, truth)
        if cov is None:
            continue
        # A joint the estimate lacks starts at the truth without weight (the bones place it) and stays out of
        # the figures, as `edgepose eval` leaves out the joints a pose file does not have.
        valid = np.isfinite(points).all(axis=-1, keepdims=True)
        bones = with_true_bones(np.where(valid, points, truth), np.where(valid, cov, [1e4, 0, 0, 1e4, 0, 1e4]), truth,
                                sigma_m=args.bone_sigma_m)
        bones = np.where(valid, bones, np.nan)
        rows[name + " + true bones"] = per_class(bones, truth)
        rows[name + " + true bones + best causal filter"] = per_class(best_causal_filter(bones, truth), truth)
    reference = rows["baseline DLT"]["average"]
    if args.json:
        print(json.dumps({"rig": args.rig, "persons": args.persons, "seed": args.seed, "frames": T,
                          "mpjpe_mm": rows}, indent=1))
        return
    print(f"{args.rig}, {P} persons, seed {args.seed}, {T} frames; MPJPE mm, ground-truth association")
    width = max(len(name) for name in rows)
    print(f"{'estimator':{width}s} " + " ".join(f"{k[:6]:>6s}" for k in CLASSES) + "    avg  ratio")
    for name, row in rows.items():
        print(f"{name:{width}s} " + " ".join(f"{row[k]:6.1f}" for k in CLASSES) +
              f" {row['average']:6.1f} {row['average'] / reference:6.3f}")


if __name__ == "__main__":
    main()
