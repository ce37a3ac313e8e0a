"""The sensor's config: every key, its default (the paper's reference values where it gives them) and its check."""
from typing import Any, Dict, Optional

from .config_common import SECURITY_MODE, logging_section
from .config_schema import (
    Field,
    boolean,
    choice,
    config_version,
    endpoint,
    endpoint_list,
    identifier,
    int_range,
    non_negative_int,
    number,
    optional,
    positive_int,
    text,
)

KEYS = "/var/lib/edgepose/keys/"   # where provisioning puts a board's keys
MAX_ENDPOINTS = 8   # backends one sensor sends to at most (a border camera of a zone split: its zones')
# Bounds of the capture settings: past any camera a sensor runs (a 16K image side, 1000 fps), so that a typo's
# exponent is refused in the config, not met as a camera that cannot open or a frame buffer that cannot be made.
MAX_IMAGE_PX = 16384
MAX_CAMERA_FPS = 1000


def _model(kind: str) -> Dict[str, Field]:
    return {
        "spec": Field(None, optional(text), "model spec YAML written by `edgepose models fetch` (%s)" % kind, True),
        "cpu": Field(None, optional(text), "float or quantised .tflite for the CPU interpreter", True),
        "edgetpu": Field(None, optional(text), "_edgetpu.tflite compiled for the Edge TPU, or null", True),
    }


SENSOR_SCHEMA = {
    "version": Field(1, config_version, "config version, bumped by every push; older or equal offers are rejected"),
    "sensor": {"id": Field("cam1", identifier, "sensor id: names this sensor on the wire and in the calibration")},
    "camera": {
        "source": Field("/dev/video0", text, "V4L2 device, video file or folder of images (relative: to the config)",
                        True),
        "width": Field(640, int_range(1, MAX_IMAGE_PX), "capture width px (Coral camera: 640, 1280, 1920)"),
        "height": Field(480, int_range(1, MAX_IMAGE_PX), "capture height px (Coral camera: 480, 720, 1080)"),
        "fps": Field(30, int_range(1, MAX_CAMERA_FPS), "capture frames per second"),
    },
    "runtime": {"device": Field("auto", choice("auto", "cpu", "pci:0", "usb", ":0"),
                                "Edge TPU to use; auto falls back to the CPU interpreter")},
    "models": {"detector": _model("detector"), "pose": _model("pose")},
    "detector": {
        "period_s": Field(1.0, number(0, 3600, low_open=True), "seconds between detector runs while persons are tracked"),
        "score_threshold": Field(0.5, number(0, 1), "minimum person score"),
        "nms_iou": Field(0.4, number(0, 1), "non-maximum suppression IoU"),
    },
    "crop": {
        "aspect": Field(0.75, number(0, 10, low_open=True), "crop width / height (the pose net input's)"),
        "scale": Field(1.25, number(1, 4), "enlargement of the padded box"),
        "keypoint_threshold": Field(0.3, number(0, 1), "joints above it define the next frame's crop"),
        "max_persons": Field(6, positive_int, "crops per frame at most"),
        "suppress_iou": Field(0.6, number(0, 1), "detected persons whose own boxes (not their crops, which are "
                              "widened and enlarged) overlap above this IoU are one, the better scored"),
        "suppress_oks": Field(0.5, number(0, 1), "tracked crops whose skeletons agree above this (OKS-like: mean "
                              "over the confident joints both see, at least crop.min_joints, see crop.oks_sigma) hold "
                              "one person: the better scored stays (different persons' true skeletons in the shelf "
                              "and lab16 demos: 99 % below 0.38; one person's two crops: 0.58 and up)"),
        "oks_sigma": Field(0.05, number(0, 1, low_open=True), "joints of two crops this share of the person's size "
                           "(its confident joints' box) apart agree by exp(-1/2) (crop.suppress_oks)"),
        "min_joints": Field(4, positive_int, "a person with fewer confident joints is dropped until the next detection"),
        "match_iou": Field(0.3, number(0, 1), "a detection keeps the track id of the crop it overlaps by this IoU"),
        "rotate": Field(True, boolean, "turn crops upright: by the detector's alignment keypoints, then the hips -> "
                                       "shoulders direction"),
        "prior_weight": Field(0.1, number(0, 1, high_open=True),
                              "weight, times the share of joints missing, of the prior box (the backend's box of the person, "
                              "else the last crop) in the next crop"),
        "min_step": Field(0.9, number(0, 1, low_open=True),
                          "while joints are missing a crop shrinks to no less than this share of its size per frame"),
        "redetect_conf": Field(0.4, number(0, 1), "mean joint confidence below it asks for a detection at once"),
        "min_size_px": Field(16.0, number(0, 100000), "a crop lower than this (image px) asks for a detection at once"),
        "redetect_min_interval_s": Field(0.25, number(0, 3600),
                                         "seconds at least between the detections degenerate crops ask for before "
                                         "detector.period_s (0: on the next frame)"),
    },
    "heatmap": {
        "valid_threshold": Field(0.3, number(0, 1), "joints with a lower peak are absent"),
        "cov_threshold": Field(0.05, number(0, 1), "heatmap values above it enter the covariance (paper eq. 2)"),
        "cov_window": Field(15, positive_int, "half-size of the covariance window in heatmap px"),
        "cov_scale": Field(0.39, number(0, 100, low_open=True), "covariance calibration: error^2 / spread^2 of the net "
                           "(0.39: the fetched BlazePose model, measured by `edgepose fit-cov`)"),
        "centroid_px": Field(2, non_negative_int, "a seen joint sits at the weighted mean of the heatmap px this near "
                             "its peak (sub-cell position); 0: the peak moved a quarter px toward the higher neighbour"),
    },
    "feedback": {
        "enabled": Field(True, boolean, "fuse the backend's feedback into the heatmaps"),
        "endpoint": Field("tcp://localhost:5556", endpoint, "backend's feedback PUB socket"),
        "endpoints": Field(None, optional(endpoint_list(MAX_ENDPOINTS)),
                           "feedback PUB sockets of several backends (a border camera of a zone split: each zone's, "
                           "`edgepose zones split` writes them); null: feedback.endpoint alone"),
        "duplicate_share": Field(0.1, number(0, 1), "persons of two backends' feedback whose joints lie this share of "
                                 "the person's size (its joints' box) apart or closer are one person (zones share "
                                 "border cameras): the newer prediction is fused, the other dropped"),
        "max_age_s": Field(1.0, number(0, 60, low_open=True), "older feedback is ignored"),
        "min_iou": Field(0.4, number(0, 1), "feedback persons matching a crop below this IoU are ignored"),
        "match_sigma_px": Field(3.0, number(0, 100, low_open=True),
                                "feedback joints this far (heatmap px) from a crop's detected ones agree by exp(-1/2)"),
        "min_agreement": Field(0.4, number(0, 1),
                               "feedback persons agreeing less with a crop's own detection are not fused into it"),
        "protect_conf": Field(0.7, number(0, 1),
                              "a joint the net sees with a higher peak keeps it where the feedback is 3 match sigmas away"),
        "alpha": Field(0.056, number(0, 1, high_open=True), "additive gain (paper eq. 5)"),
        "beta": Field(0.876, number(0, 1, high_open=True), "multiplicative gain (paper eq. 5)"),
        "sigma_floor_px": Field(1.5, number(0, 100, low_open=True), "added to the feedback sigma, heatmap px"),
        "sigma_cap_px": Field(10.0, number(0, 100, low_open=True), "feedback sigma is capped here, heatmap px"),
        "conf_share": Field(0.5, number(0, 1, high_open=True),
                            "share of the feedback's confidence a joint gets from it (one the net misses: at most this)"),
        "snap_px": Field(2, non_negative_int, "a joint the net sees is placed at its detected map's mode within this "
                         "many heatmap px of the fused peak (the feedback chooses, the detection places); 0: the fused peak"),
        "unflip_threshold": Field(0.3, number(0, 1), "a crop whose joints above this peak value sit on the feedback's "
                                  "mirror joints has its left and right swapped before the fusion; 0: never"),
    },
    "sender": {
        "endpoint": Field("tcp://localhost:5555", endpoint, "backend's Frame2D PULL socket"),
        "endpoints": Field(None, optional(endpoint_list(MAX_ENDPOINTS)),
                           "Frame2D PULL sockets of several backends, every frame to each (own PUSH socket and "
                           "queue: a dead one does not hold up the others; a border camera of a zone split: each "
                           "zone's, `edgepose zones split` writes them); null: sender.endpoint alone"),
        "sndhwm": Field(4, positive_int, "frames queued at most while the backend is away"),
        "linger_ms": Field(200, non_negative_int, "how long a closing socket may still send"),
    },
    "clock": {
        "wait_sync_s": Field(60.0, number(0, 80), "seconds a live camera waits at start for chrony to report sync "
                             "before the first stamp (the unit's TimeoutStartSec of 150 s covers it and the models' "
                             "loading); 0: no wait"),
        "max_offset_ms": Field(5.0, number(0, 10000, low_open=True),
                               "chrony offset beyond which the clock counts as unsynchronised (frames flagged)"),
    },
    "logging": logging_section(),
    "security": {
        "mode": SECURITY_MODE,
        "secret_key": Field(None, optional(text),
                            "this sensor's ID.key_secret (0600); null: /var/lib/edgepose/keys/<sensor.id>.key_secret", True),
        "backend_public_key": Field(KEYS + "backend.key", text, "the backend's public key (frames, feedback)", True),
        "fleet_public_key": Field(KEYS + "fleet.key", text, "the fleet's public key: config only from it", True),
    },
    "fleet": {
        "endpoint": Field(None, optional(endpoint), "fleet ROUTER (tcp://host:5560) for remote config; null: none"),
        "status_interval_s": Field(5.0, number(0, 3600, low_open=True), "seconds between status messages and hellos"),
        "health_timeout_s": Field(20.0, number(0, 600, low_open=True),
                                  "a new config must send a frame within this, else it is rolled back"),
    },
}


def check_sensor(config: Dict[str, Any]) -> Optional[str]:
    """Checks across keys; None when fine, else the problem."""
    gains = config["feedback"]
    if gains["alpha"] + gains["beta"] >= 1:
        return "feedback.alpha + feedback.beta: expected a sum below 1, got %g" % (gains["alpha"] + gains["beta"])
    for section in ("sender", "feedback"):
        one, listed = config[section]["endpoint"], config[section]["endpoints"]
        if listed is not None and one != SENSOR_SCHEMA[section]["endpoint"].default and one not in listed:
            return ("%s.endpoint %s is not in %s.endpoints %s: give the list alone (%s.endpoints) or the one "
                    "endpoint alone (%s.endpoint)" % (section, one, section, listed, section, section))
    return None
