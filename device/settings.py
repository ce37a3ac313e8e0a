"""The sensor pipeline's heatmap and feedback parameters, built from a validated sensor config.

The config schema (proto/config_sensor.py) owns every default: `default_heatmap_settings()` and
`default_feedback_settings()` are the schema's, so code and tests that build a pipeline without a config run
what a deployed sensor runs.
"""

from typing import Any, Dict, NamedTuple, Optional

from edgepose.proto.config import parse_sensor_config

from .feedback import FeedbackGains


class HeatmapSettings(NamedTuple):
    """Heatmap post-processing parameters (the `heatmap` config section, ``proto.config_sensor``)."""

    valid_threshold: float
    cov_threshold: float
    cov_window: int
    cov_scale: float
    centroid_px: int


class FeedbackSettings(NamedTuple):
    """Feedback use (the `feedback` config section): freshness bounds (age, and how far after the capture a
    prediction may land), matching (box overlap, then agreement with the crop's own detection:
    `feedback.joint_agreement`), which joints the net sees too clearly to be moved by a distant prediction
    (`protect_conf`, None: none), rendering, the gains of eq. 5 and the share of the feedback's confidence a
    joint may get from it."""

    max_age_s: float
    min_iou: float
    match_sigma_px: float
    min_agreement: float
    protect_conf: Optional[float]
    sigma_floor_px: float
    sigma_cap_px: float
    gains: FeedbackGains
    conf_share: float
    snap_px: int
    unflip_threshold: float
    duplicate_share: float  # several backends' copies of one person (`feedback_merge.same_persons`)
    max_ahead_s: float = 0.005  # a clock-jitter allowance, not a tuning knob: not in the config


def heatmap_settings(config: Dict[str, Any]) -> HeatmapSettings:
    heat = config["heatmap"]
    return HeatmapSettings(heat["valid_threshold"], heat["cov_threshold"], heat["cov_window"], heat["cov_scale"],
                           heat["centroid_px"])


def feedback_settings(config: Dict[str, Any]) -> FeedbackSettings:
    feedback = config["feedback"]
    return FeedbackSettings(max_age_s=feedback["max_age_s"], min_iou=feedback["min_iou"],
                            match_sigma_px=feedback["match_sigma_px"], min_agreement=feedback["min_agreement"],
                            protect_conf=feedback["protect_conf"],
                            sigma_floor_px=feedback["sigma_floor_px"], sigma_cap_px=feedback["sigma_cap_px"],
                            gains=FeedbackGains(alpha=feedback["alpha"], beta=feedback["beta"]),
                            conf_share=feedback["conf_share"], snap_px=feedback["snap_px"],
                            unflip_threshold=feedback["unflip_threshold"],
                            duplicate_share=feedback["duplicate_share"])


def default_heatmap_settings() -> HeatmapSettings:
    return heatmap_settings(parse_sensor_config("{}"))


def default_feedback_settings() -> FeedbackSettings:
    return feedback_settings(parse_sensor_config("{}"))
