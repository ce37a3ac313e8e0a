"""Raw 2D accuracy of the simulated pose net, measured as the paper measures a real one (Table II: JDR).

Crops come from the ground-truth joints padded like detector boxes (``device.crops.crop_boxes``), heatmaps
are decoded by the device's real post-processing, and a joint counts as detected within half the head size.
Only persons entirely inside the image are scored, as with H3.6M's ground-truth crops.
"""
import time
from typing import Dict

import numpy as np
from edgepose.backend.metrics import by_class, head_size_px, jdr
from edgepose.device.crops import crop_affine, crop_boxes, invert_affine
from edgepose.device.heatmaps import postprocess

from .rigs import make_rig
from .sensor_model import HEATMAP_SIZE, SimulatedPoseNet


def ground_truth_crops(pixels: np.ndarray) -> np.ndarray:
    """Image->heatmap affines (P, 2, 3) of crops around persons' ground-truth pixels (P, 17, 2)."""
    boxes = np.concatenate([pixels.min(axis=1), pixels.max(axis=1)], axis=1)
    return crop_affine(crop_boxes(boxes), (HEATMAP_SIZE[1], HEATMAP_SIZE[0]))


def decode_ground_truth_crops(net: SimulatedPoseNet, frame_stride: int = 3) -> Dict[str, np.ndarray]:
    """Decoded joints and confidences of every fully visible person in every `frame_stride`-th frame, with
    the ground truth: joints (N, 17, 2), conf (N, 17), gt (N, 17, 2), head (N,) px, occluded (N, 17), and
    the pose net's time in seconds."""
    out = {k: [] for k in ("joints", "conf", "gt", "head", "occluded")}
    seconds = 0.0
    for frame in range(0, net.frames, frame_stride):
        view = net.view(frame)
        persons = np.flatnonzero(view.in_image.all(axis=1))
        if len(persons) == 0:
            continue
        affines = ground_truth_crops(view.pixels[persons])
        start = time.perf_counter()
        heatmaps = net.heatmaps(affines, frame)
        seconds += time.perf_counter() - start
        decoded = postprocess(heatmaps.transpose(0, 3, 1, 2), invert_affine(affines))
        out["joints"].append(decoded.joints)
        out["conf"].append(decoded.conf)
        out["gt"].append(view.pixels[persons])
        out["head"].append(head_size_px(net.scene.joints[frame][persons], net.camera))
        out["occluded"].append((view.occluded_self | view.occluded_other)[persons])
    if not out["gt"]:
        raise ValueError("no person was entirely inside the image in any frame: simulate longer or more persons")
    result = {k: np.concatenate(v) for k, v in out.items()}
    result["seconds"] = np.array(seconds)
    return result


def raw_accuracy(rig: str = "h36m", persons: int = 1, seconds: float = 20.0, seed: int = 0,
                 frame_stride: int = 3) -> Dict[str, object]:
    """JDR and mean pixel error of valid joints per joint class over all cameras of `rig`, the share of
    occluded joints, and the simulated pose net's milliseconds per crop."""
    decoded = [decode_ground_truth_crops(SimulatedPoseNet.from_rig(rig, camera, seed, persons=persons,
                                                                   seconds=seconds), frame_stride)
               for camera in range(len(make_rig(rig).cameras))]
    d = {k: np.concatenate([x[k] for x in decoded]) for k in ("joints", "conf", "gt", "head", "occluded")}
    valid = d["conf"] > 0
    return {"rig": rig, "persons": persons, "crops": len(d["gt"]),
            "occluded_fraction": float(d["occluded"].mean()),
            "jdr": jdr(d["joints"], d["gt"], d["head"], pred_valid=valid),
            "mean_error_px": by_class(np.linalg.norm(d["joints"] - d["gt"], axis=-1), valid),
            "ms_per_crop": 1000.0 * float(sum(x["seconds"] for x in decoded)) / len(d["gt"])}
