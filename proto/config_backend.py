"""The backend's config: every key, its default (the paper's reference values where it gives them) and its check."""
from typing import Any, Dict, Optional

from .config_common import SECURITY_MODE, logging_section
from .config_schema import Field, boolean, choice, endpoint, number, optional, positive_int, text
from .topics import FEEDBACK_ENDPOINT, FRAMES_ENDPOINT, SKELETONS_ENDPOINT

STATE = "/var/lib/edgepose-backend/"   # the unit's StateDirectory

def _box(value: Any) -> Optional[str]:
    """Six finite numbers, each of the first three below the one three places on."""
    ok = (isinstance(value, list) and len(value) == 6
          and all(isinstance(v, (int, float)) and not isinstance(v, bool) and abs(v) < float("inf") for v in value)
          and all(value[i] < value[i + 3] for i in range(3)))
    return None if ok else "expected [x_min, y_min, z_min, x_max, y_max, z_max] with each minimum below its maximum"


def _at_least_two(value: Any) -> Optional[str]:
    return None if isinstance(value, int) and not isinstance(value, bool) and value >= 2 else "expected an integer >= 2"


BACKEND_SCHEMA = {
    "calibration": Field(None, optional(text), "camera calibration (TOML, JSON/YAML or Shelf/Campus JSON)", True),
    "endpoints": {
        "frames": Field(FRAMES_ENDPOINT, endpoint, "PULL socket the sensors push Frame2D to"),
        "feedback": Field(FEEDBACK_ENDPOINT, endpoint, "PUB socket of Feedback2D, one topic per sensor"),
        "skeletons": Field(SKELETONS_ENDPOINT, endpoint, "PUB socket of Skeletons3D for consumers"),
    },
    "sync": {
        "max_skew_s": Field(0.067, number(0, 10), "a camera farther than this from the set's pivot is left out of it"),
        "max_wait_s": Field(0.1, number(0, 10), "longest a set waits for closer frames; above the sensors' latency spread"),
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
        "member_gate": Field(0.1, number(0, 10, low_open=True), "largest epipolar cost of a detection to any one "
                             "member of the hypothesis it joins (the mean is gated by gate)"),
        "prune_pairs": Field(True, boolean, "compare detections only across camera pairs whose frusta (cut to the "
                             "depth range and volume) overlap"),
        "min_depth_m": Field(0.3, number(0, 1000), "nearest depth a person is looked for at, metres from a camera"),
        "max_depth_m": Field(30.0, number(0, 1000, low_open=True), "farthest depth a person is looked for at, metres"),
        "volume_m": Field(None, optional(_box), "world box persons can be in, [x_min, y_min, z_min, x_max, y_max, "
                          "z_max] metres (prunes camera pairs, judges two-view groups); null: anywhere"),
        "track_proposals": Field(True, boolean, "the tracks' predictions claim the detections near their "
                                 "projections before the epipolar matching"),
        "proposal_gate_m": Field(0.3, number(0, 100, low_open=True), "largest mean joint distance (across the ray, "
                                 "metres) of a detection from a projected prediction or two-view point"),
        "two_view_support": Field(True, boolean, "a group seen in two views only needs a track's support, or a "
                                  "plausible 3D person that the other views do not contradict (epipolar ghost)"),
        "plausible_fraction": Field(0.8, number(0, 1), "share of a two-view person's joints inside depth range and "
                                    "volume, and of its limbs within the bone ratios, that makes it plausible"),
        "bone_ratio_min": Field(0.5, number(0, 100, low_open=True), "shortest plausible limb, x its prior length"),
        "bone_ratio_max": Field(1.8, number(0, 100, low_open=True), "longest plausible limb, x its prior length"),
        "claim_anchors": Field(6, _at_least_two, "a track's claimed detections are checked (epipolar cost) against "
                               "this many of them, those nearest its projections, not against all"),
        "ghost_ratio": Field(4.0, number(0, 100, low_open=True), "a two-view group unseen where other views should "
                             "see it is a ghost when one of its detections agrees with another person's within "
                             "this many times its own pair cost"),
    },
    "triangulation": {
        "weak_min_conf": Field(0.05, number(0, 1), "views above this confidence, too weak to triangulate from "
                               "(association.min_conf), join the refinement of a joint the confident views "
                               "triangulate (method mahalanobis; their larger sigmas weigh them)"),
        "outlier_px": Field(30.0, number(0, 1e6, low_open=True), "a view whose reprojection error exceeds it is dropped"),
        "ut_kappa": Field(0.5, number(0, 100), "unscented transform kappa (method paper)"),
        "method": Field("mahalanobis", choice("mahalanobis", "paper"),
                        "mahalanobis: the weighted DLT refined to the robust minimum of the views' Mahalanobis "
                        "reprojection errors; paper: the weighted DLT (eq. 4) + UT alone"),
        "robust_loss": Field("huber", choice("huber", "cauchy", "none"), "robust loss on each view's Mahalanobis distance"),
        "robust_scale": Field(2.0, number(0, 100, low_open=True),
                              "Mahalanobis distance (sigmas) beyond which the loss discounts a view"),
        "gate": Field(5.0, number(0, 1e6, low_open=True),
                      "after refinement the worst view beyond this many sigmas is dropped (>= 2 kept)"),
        "iterations": Field(10, positive_int, "Gauss-Newton steps per joint at most"),
        "tolerance_m": Field(1e-5, number(0, 1, low_open=True), "a shorter Gauss-Newton step ends the refinement, metres"),
        "sigma_floor_px": Field(0.5, number(0, 100, low_open=True), "added in quadrature to every view's 2D sigmas, pixels"),
        "residual_scale": Field(True, boolean, "scale each person's 3D covariances by the a-posteriori variance "
                                "factor of its reprojection residuals (method mahalanobis)"),
        "residual_prior_dof": Field(2.0, number(0, 1e6, low_open=True), "the factor's prior weight (factor 1), "
                                    "in degrees of freedom"),
        "swap_check": Field(True, boolean, "swap back a view's left/right joints that the other views see mirrored"),
        "swap_ratio": Field(0.5, number(0, 1, low_open=True),
                            "swap when the pair's reprojection error drops below this fraction"),
        "swap_margin_px": Field(15.0, number(0, 1e6),
                                "... and by more than this many pixels (both joints together; closer pairs never swap)"),
    },
    "noise_model": {
        "size_fraction": Field(0.017, number(0, 1), "2D sigma of detections without covariances (OpenPose, VoxelPose "
                               "pickles): this fraction of the person's size in the image, px per px (default: "
                               "edgepose fit-noise on the Pose2Sim demo, docs/design.md)"),
        "conf_slope": Field(0.0135, number(0, 1), "plus this fraction of the size times (1 - confidence)"),
        "floor_px": Field(1.0, number(0, 1000, low_open=True), "and at least this many pixels "
                          "(`edgepose fit-noise` fits all three)"),
    },
    "skeleton_model": {
        "enabled": Field(True, boolean, "fit the bone-length factor graph (else raw triangulation)"),
        "iterations": Field(5, positive_int, "Levenberg-Marquardt iterations at most"),
        "solver": Field("numpy", choice("numpy", "gtsam"), "compiled Gauss-Newton (numba; faster) or gtsam (reference)"),
        "motion_prior": Field(True, boolean, "the track's constant-velocity prediction is a factor on measured joints too"),
        "motion_fusion": Field("intersection", choice("intersection", "product"), "how the prediction joins a measured "
                               "joint: covariance intersection (consistent when the track's past detection errors "
                               "persist into this frame's, as real ones drift slowly) or the product of Gaussians "
                               "(independent errors; overconfident covariances on few views: h36m rig NEES 2.0)"),
        "learn_bones": Field(True, boolean, "each track learns its person's bone lengths from the triangulated "
                             "joints; they replace the population priors in the graph"),
        "bone_sigma_m": Field(0.01, number(0, 1, low_open=True), "natural spread of a learned keypoint-to-keypoint "
                              "length over poses, metres (Pose2Sim's own triangulation: 11-36 mm, noise included)"),
        "bone_sample_s": Field(1.6, number(0, 3600, low_open=True), "seconds between independent bone-length "
                               "samples: twice the detection errors' correlation time (0.8 s on Pose2Sim's OpenPose)"),
        "bone_size_loading": Field(0.7, number(0, 1, high_open=True), "each limb and torso length's correlation "
                                   "with one body-size factor per person, so every bone learns from all others "
                                   "(long bones with stature: r 0.7-0.9 in Trotter & Gleser 1952's regressions; "
                                   "the low end for keypoint distances; face bones 0); 0: each bone alone"),
        "motion_sigma_scale": Field(1.0, number(0, 100), "prior sigma grows by this x per-joint speed sigma "
                                    "(0.8-2.5 m/s) x dt; 1.0 keeps the 3D covariances honest under time-correlated "
                                    "detection errors (large_room NEES 1.4; 0.25 gave 2.9)"),
    },
    "tracking": {
        "max_age_s": Field(1.0, number(0, 3600, low_open=True), "a track lives this long unobserved"),
        "min_hits": Field(3, positive_int, "observations before a track is published"),
        "gate_m": Field(0.5, number(0, 100, low_open=True), "largest mean joint distance for a match, metres"),
        "max_unseen_s": Field(0.5, number(0, 3600, low_open=True), "a joint unmeasured this long is not published or fed back"),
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
    "logging": logging_section(),
    "security": {
        "mode": SECURITY_MODE,
        "secret_key": Field(STATE + "keys/backend.key_secret", text, "the backend's backend.key_secret (0600)", True),
        "allowed_keys_dir": Field(STATE + "allowed", text, "allow-list: sensors/ID.key (frames as ID, feedback of ID) "
                                  "and consumers/NAME.key (skeletons, all feedback)", True),
        "allowed_keys_reload_s": Field(1.0, number(0, 3600, low_open=True),
                                       "seconds between re-reads of the allow-list (a removed key is cut off)"),
    },
}


def check_backend(config: Dict[str, Any]) -> Optional[str]:
    """Checks across keys; None when fine, else the problem."""
    a = config["association"]
    if a["min_depth_m"] >= a["max_depth_m"]:
        return ("association.min_depth_m (%g) must be below association.max_depth_m (%g)"
                % (a["min_depth_m"], a["max_depth_m"]))
    if a["bone_ratio_min"] >= a["bone_ratio_max"]:
        return ("association.bone_ratio_min (%g) must be below association.bone_ratio_max (%g)"
                % (a["bone_ratio_min"], a["bone_ratio_max"]))
    return None
