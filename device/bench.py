"""Per-crop timings of the sensor's CPU stages as the pipeline runs them: preprocess (warp + quantise), the crop's
maps (heatmap -> image and back), feedback (eq. 5) and postprocess.

Figures for `edgepose bench device`: 17 joints, 64x48 heatmaps, 256x192 input, a 640x480 frame, crops turned by
`ANGLE` (rotation included: the warp, the heatmap -> image map and feedback's inverse are the rotated ones).
Postprocess starts from the net's output layout (N, h, w, J) (`pipeline.channels_first` included) and reads the
fused maps against the detection, as `SensorPipeline` does when feedback is used (`postprocess_plain_ms`: no
feedback). `post_plus_feedback_ms` is maps + feedback + postprocess: all the sensor's per-crop CPU work after
the net. The figures measured are in the README's table.
"""
import platform
import time
from typing import Callable, Dict

import cv2
import numpy as np

from . import crops as cropping
from .feedback import apply_feedback
from .heatmaps import postprocess
from .pipeline import channels_first
from .settings import default_feedback_settings, default_heatmap_settings

ANGLE = 0.3  # radians each crop is turned by: a leaning person
INPUT_FROM_HEATMAP = np.array([[4.0, 0.0, -0.5], [0.0, 4.0, -0.5]])  # a stride-4 net's cells (BlazePose's)


def _median_ms(run: Callable[[], object], runs: int) -> float:
    run()
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return float(np.median(times) * 1e3)


def _gaussian_heatmaps(centres: np.ndarray, sigma: float, hw: tuple,
                       rng: np.random.RandomState) -> np.ndarray:
    """Heatmaps (N, J, h, w) float32 like a pose net's: a Gaussian per joint plus low background noise."""
    ys, xs = np.mgrid[0:hw[0], 0:hw[1]]
    d2 = (xs - centres[..., :1, None]) ** 2 + (ys - centres[..., 1:, None]) ** 2
    maps = 0.8 * np.exp(-0.5 * d2 / sigma ** 2) + rng.uniform(0.0, 0.02, d2.shape)
    return maps.astype(np.float32)


def bench_device(runs: int = 300, num_crops: int = 1, num_joints: int = 17,
                 seed: int = 0) -> Dict[str, object]:
    """Median wall-clock milliseconds per crop of each stage over `runs` runs on `num_crops` crops at a time
    (feedback includes matching the feedback person to the crops), with what was measured."""
    rng = np.random.RandomState(seed)
    input_hw, heatmap_hw, frame_hw = (256, 192), (64, 48), (480, 640)
    image = rng.randint(0, 256, frame_hw + (3,)).astype(np.uint8)
    person = np.array([[250.0, 80.0, 390.0, 420.0]])
    crop = cropping.crop_boxes(person)
    boxes = np.repeat(crop, num_crops, axis=0)
    angles = np.full(num_crops, ANGLE)
    quant = cropping.Quantisation(scale=1.0 / 255, zero_point=-128, dtype=np.int8)
    image_from_heatmap = cropping.heatmap_affine(boxes, input_hw[::-1], INPUT_FROM_HEATMAP, angles)
    heatmap_from_image = cropping.invert_affine(image_from_heatmap)
    centres = rng.uniform([8, 8], [40, 56], (num_crops, num_joints, 2))
    heatmaps = _gaussian_heatmaps(centres, 2.0, heatmap_hw, rng)
    fb_joints = cropping.apply_affine(image_from_heatmap, centres + rng.normal(0, 1.0, centres.shape))[:1]
    # One feedback person per crop, built outside the timed calls.
    fb_joints = np.repeat(fb_joints, num_crops, axis=0)
    fb_cov = np.tile([60.0, 10.0, 40.0], (num_crops, num_joints, 1))
    fb_conf = np.full((num_crops, num_joints), 0.9)
    settings = default_feedback_settings()
    options = dict(min_iou=settings.min_iou, sigma_floor=settings.sigma_floor_px, sigma_cap=settings.sigma_cap_px,
                   match_sigma=settings.match_sigma_px, min_agreement=settings.min_agreement,
                   protect_conf=settings.protect_conf, unflip_threshold=settings.unflip_threshold)
    gains = settings.gains
    centroid_px = default_heatmap_settings().centroid_px

    def preprocess_all() -> None:
        for box in boxes:
            cropping.preprocess(image, box, input_hw, quant=quant, angle=ANGLE)

    def feedback_all() -> None:
        apply_feedback(heatmaps, boxes, heatmap_from_image, fb_joints, fb_cov, fb_conf, gains, **options)

    raw = np.ascontiguousarray(np.moveaxis(heatmaps, 1, -1))  # as the net gives them (N, h, w, J)
    applied = apply_feedback(heatmaps, boxes, heatmap_from_image, fb_joints, fb_cov, fb_conf, gains, **options)

    def maps_all() -> None:
        cropping.invert_affine(cropping.heatmap_affine(boxes, input_hw[::-1], INPUT_FROM_HEATMAP, angles))

    def postprocess_fused() -> None:
        postprocess(applied.heatmaps, image_from_heatmap, detected=channels_first(raw), feedback=applied.joints,
                    conf_share=settings.conf_share, snap_px=settings.snap_px, centroid_px=centroid_px)

    figures = {
        "preprocess_ms": _median_ms(preprocess_all, runs) / num_crops,
        "maps_ms": _median_ms(maps_all, runs) / num_crops,
        "postprocess_ms": _median_ms(postprocess_fused, runs) / num_crops,
        "postprocess_plain_ms": _median_ms(lambda: postprocess(channels_first(raw), image_from_heatmap,
                                                               centroid_px=centroid_px), runs) / num_crops,
        "feedback_ms": _median_ms(feedback_all, runs) / num_crops,
    }
    figures["post_plus_feedback_ms"] = figures["maps_ms"] + figures["postprocess_ms"] + figures["feedback_ms"]
    figures.update(runs=runs, crops=num_crops, joints=num_joints, angle=ANGLE, input_hw=list(input_hw),
                   heatmap_hw=list(heatmap_hw), frame_hw=list(frame_hw), input_dtype="int8",
                   python=platform.python_version(), numpy=np.__version__, opencv=cv2.__version__)
    return figures
