"""2D noise model for detections that come without covariances (OpenPose JSON, VoxelPose pickles, any detector
that gives only confidences).

A joint's pixel error scales with the person's size in the image (a detector's error is a fraction of the
body, so a person twice as far has half the pixel error, and the metric error stays about the same) and grows
as the confidence falls:

    sigma_px = max(floor_px, size_px * (size_fraction + conf_slope * (1 - conf)))

`size_px` is the larger side of the box around the person's present joints. The constants live in the
backend config (``noise_model.*``) and ``edgepose fit-noise`` fits them from the multi-view consistency of a
recording (``backend.noise_fit``). Sensor Frame2D messages keep their heatmap covariances.
"""
import functools
from typing import Any, Dict, NamedTuple

import numpy as np
from edgepose.proto.config import parse_backend_config


class NoiseModel(NamedTuple):
    """The constants of the model (see the module docstring); `default_noise_model` has the config's
    defaults."""

    size_fraction: float
    conf_slope: float
    floor_px: float

    def sigma_px(self, conf: np.ndarray, size_px: np.ndarray) -> np.ndarray:
        """Pixel sigma per joint for confidences (...) and person sizes broadcast against them."""
        conf = np.clip(np.asarray(conf, dtype=np.float64), 0.0, 1.0)
        scale = self.size_fraction + self.conf_slope * (1.0 - conf)
        return np.maximum(self.floor_px, np.asarray(size_px, dtype=np.float64) * scale)

    def cov(self, conf: np.ndarray, size_px: np.ndarray) -> np.ndarray:
        """Isotropic packed covariances (..., 3) = xx, xy, yy in px^2 for confidences (...) and sizes."""
        variance = self.sigma_px(conf, size_px) ** 2
        return np.stack([variance, np.zeros_like(variance), variance], axis=-1)


def person_size_px(joints: np.ndarray, present: np.ndarray) -> np.ndarray:
    """Larger side (P,) of the box around each person's present joints (P, J, 2); 0 without joints."""
    present = np.asarray(present, dtype=bool)
    lo = np.where(present[..., None], joints, np.inf).min(axis=-2)
    hi = np.where(present[..., None], joints, -np.inf).max(axis=-2)
    side = np.where(present.any(axis=-1)[..., None], hi - lo, 0.0)
    return side.max(axis=-1)


def noise_model_from_config(config: Dict[str, Any]) -> NoiseModel:
    """The model a backend config (``edgepose.proto.config.load_backend_config``) names."""
    section = config["noise_model"]
    return NoiseModel(size_fraction=section["size_fraction"], conf_slope=section["conf_slope"],
                      floor_px=section["floor_px"])


@functools.lru_cache(maxsize=1)
def default_noise_model() -> NoiseModel:
    """The model of the backend config's defaults (``noise_model.*`` in ``proto.config_backend``)."""
    return noise_model_from_config(parse_backend_config("{}"))
