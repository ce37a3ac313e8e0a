"""The backend's config: every key, its default (DESIGN.md section 5) and its check."""
from typing import Any, Dict, Optional

from .config_schema import Field, boolean, choice, endpoint, number, optional, positive_int, text
from .topics import FEEDBACK_ENDPOINT, FRAMES_ENDPOINT, SKELETONS_ENDPOINT

STATE = "/var/lib/edgepose-backend/"   # the unit's StateDirectory

BACKEND_SCHEMA = {
    "calibration": Field(None, optional(text), "camera calibration (TOML, JSON/YAML or Shelf/Campus JSON)", True),
    "endpoints": {
        "frames": Field(FRAMES_ENDPOINT, endpoint, "PULL socket the sensors push Frame2D to"),
        "feedback": Field(FEEDBACK_ENDPOINT, endpoint, "PUB socket of Feedback2D, one topic per sensor"),
        "skeletons": Field(SKELETONS_ENDPOINT, endpoint, "PUB socket of Skeletons3D for consumers"),
    },
    "sync": {
        "max_skew_s": Field(0.067, number(0, 10), "a camera older than the newest by more is left out of the set"),
        "sensor_timeout_s": Field(2.0, number(0, 3600, low_open=True), "a silent sensor is dropped after this"),
        "max_future_s": Field(0.5, number(0, 3600), "a frame captured further ahead of the backend's clock is dropped (counted)"),
        "max_past_s": Field(30.0, number(0, 86400), "a frame captured longer ago than this is dropped (counted)"),
        "max_publish_age_s": Field(1.0, number(0, 3600, low_open=True), "a frame set older than this (after a stall) is "
                                   "dropped, not fused and published"),
    },
    "association": {
        "gate": Field(0.05, number(0, 10, low_open=True), "epipolar distance gate, normalised image coordinates"),
        "min_conf": Field(0.3, number(0, 1), "joints must be this confident in both views"),
        "min_views": Field(2, positive_int, "a person must be seen in this many views"),
    },
    "triangulation": {
        "outlier_px": Field(30.0, number(0, 1e6, low_open=True), "a view whose reprojection error exceeds it is dropped"),
        "ut_kappa": Field(0.5, number(0, 100), "unscented transform kappa"),
    },
    "skeleton_model": {
        "enabled": Field(True, boolean, "fit the bone-length factor graph (else raw triangulation)"),
        "iterations": Field(5, positive_int, "Levenberg-Marquardt iterations at most"),
        "solver": Field("numpy", choice("numpy", "gtsam"), "compiled Gauss-Newton (numba; faster) or gtsam (reference)"),
    },
    "tracking": {
        "max_age_s": Field(1.0, number(0, 3600, low_open=True), "a track lives this long unobserved"),
        "min_hits": Field(3, positive_int, "observations before a track is published"),
        "gate_m": Field(0.5, number(0, 100, low_open=True), "largest mean joint distance for a match, metres"),
    },
    "prediction": {
        "velocity_frames": Field(3, positive_int, "frames the joint velocity is averaged over"),
        "default_delay_s": Field(0.1, number(0, 10), "pipeline delay assumed before sensors report one"),
        "noise_m": Field(0.12, number(0, 10), "isotropic noise added to the predicted joints, metres"),
    },
    "feedback": {"enabled": Field(True, boolean, "send semantic feedback to the sensors")},
    "output": {"jsonl": Field(None, optional(text), "also write Skeletons3D as JSON lines to this file", True, True),
               "mcap": Field(None, optional(text), "record the session (every Frame2D received, Feedback2D and "
                             "Skeletons3D sent) to this MCAP file; `edgepose replay --mcap` runs it again", True, True)},
    "logging": {
        "level": Field("INFO", choice("DEBUG", "INFO", "WARNING", "ERROR"), "log level"),
        "interval_s": Field(5.0, number(0, 3600, low_open=True), "seconds between statistics lines"),
    },
    "security": {
        "mode": Field("curve", choice("curve", "plain"), "curve: encrypted, keys checked; plain: lab bench only (warns)"),
        "secret_key": Field(STATE + "keys/backend.key_secret", text, "the backend's backend.key_secret (0600)", True),
        "allowed_keys_dir": Field(STATE + "allowed", text, "folder of the clients' (sensors, consumers) public keys", True),
    },
}


def check_backend(config: Dict[str, Any]) -> Optional[str]:
    """Checks across keys; None when fine, else the problem."""
    return None
