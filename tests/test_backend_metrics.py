"""Evaluation metrics against hand-computed cases: JDR, MPJPE, reprojection error, matching, COCO->Shelf, PCP."""
import numpy as np
import pytest
from edgepose.backend.evaluate import jdr_of_detections
from edgepose.backend.metrics import (
    PCP_GROUPS,
    by_class,
    coco17_to_shelf14,
    detected,
    head_size_px,
    jdr,
    match_persons,
    mpjpe,
    pcp,
    reprojection_errors,
)
from edgepose.proto.camera import Camera

CAMERA = Camera("c", (640, 480), [[1000.0, 0.0, 320.0], [0.0, 1000.0, 240.0], [0.0, 0.0, 1.0]])

# A 14-joint (Shelf layout) T-pose in metres, z up.
T_POSE = np.array([
    (-0.1, 0, 0), (-0.1, 0, 0.5), (-0.1, 0, 1.0), (0.1, 0, 1.0), (0.1, 0, 0.5), (0.1, 0, 0),
    (-0.7, 0, 1.5), (-0.45, 0, 1.5), (-0.2, 0, 1.5), (0.2, 0, 1.5), (0.45, 0, 1.5), (0.7, 0, 1.5),
    (0, 0, 1.6), (0, 0, 1.85)], dtype=float)


def test_by_class_averages_each_class_and_all_joints():
    values = np.arange(17, dtype=float)[None].repeat(2, axis=0)
    valid = np.ones((2, 17), dtype=bool)
    valid[1, 9] = False  # one left wrist left out: wrists = mean(9, 10, 10)
    out = by_class(values, valid)
    assert out["wrists"] == pytest.approx((9 + 10 + 10) / 3)
    assert out["shoulders"] == pytest.approx(5.5) and out["ankles"] == pytest.approx(15.5)
    assert out["average"] == pytest.approx((2 * 136 - 9) / 33)
    assert np.isnan(by_class(values, np.zeros((2, 17), dtype=bool))["hips"])


def test_head_size_is_the_neck_to_nose_length_at_the_nose_depth():
    joints = np.zeros((17, 3))
    joints[:, 2] = 5.0
    joints[5] = (0.15, 0.2, 5.0)
    joints[6] = (-0.15, 0.2, 5.0)
    assert head_size_px(joints, CAMERA) == pytest.approx(1000.0 * 0.2 / 5.0)


def test_jdr_counts_joints_within_half_the_head_size():
    gt = np.zeros((2, 17, 2))
    pred = np.zeros((2, 17, 2))
    pred[0, :, 0] = np.arange(17)  # person 0: joint j off by j px; head 20 px -> threshold 10 px
    pred[1, :, 1] = 30.0  # person 1: every joint off by 30 px; head 100 px -> threshold 50 px
    head = np.array([20.0, 100.0])
    hits = detected(pred, gt, head)
    assert hits[0].tolist() == [j <= 10 for j in range(17)] and hits[1].all()
    valid = np.ones((2, 17), dtype=bool)
    valid[1, 15] = False  # a missing prediction is a miss even where it would have been close
    rates = jdr(pred, gt, head, pred_valid=valid)
    assert rates["elbows"] == pytest.approx(1.0)  # joints 7, 8 are within 10 px
    assert rates["wrists"] == pytest.approx(1.0)  # 9 and 10 px off: on the threshold counts as detected
    assert rates["knees"] == pytest.approx(2 / 4)
    assert rates["ankles"] == pytest.approx(1 / 4)
    assert rates["average"] == pytest.approx((11 + 16) / 34)
    gt_valid = np.ones((2, 17), dtype=bool)
    gt_valid[0] = False  # only person 1 has ground truth
    assert jdr(pred, gt, head, pred_valid=valid, gt_valid=gt_valid)["ankles"] == pytest.approx(1 / 2)


def test_mpjpe_per_class_skips_missing_predictions():
    gt = np.zeros((1, 17, 3))
    pred = np.zeros((1, 17, 3))
    pred[0, 15] = (3.0, 4.0, 0.0)  # left ankle 5 off
    pred[0, 16] = np.nan  # right ankle missing
    pred[0, 9] = (0.0, 0.0, 2.0)
    out = mpjpe(pred, gt)
    assert out["ankles"] == pytest.approx(5.0)
    assert out["wrists"] == pytest.approx(1.0)
    assert out["average"] == pytest.approx(7.0 / 16)


def test_reprojection_error_in_pixels_and_nan_behind_the_camera():
    joints_3d = np.zeros((17, 3))
    joints_3d[:, 2] = 5.0
    joints_3d[16, 2] = -5.0
    joints_2d = np.tile([320.0, 240.0], (17, 1))
    joints_2d[9] += (3.0, 4.0)
    errors = reprojection_errors(joints_2d, joints_3d, CAMERA)
    assert errors[9] == pytest.approx(5.0) and errors[0] == pytest.approx(0.0)
    assert np.isnan(errors[16])
    assert by_class(errors)["wrists"] == pytest.approx(2.5)


def test_match_persons_is_one_to_one_and_gated():
    gt = np.zeros((2, 17, 3))
    gt[1] += 5.0
    pred = np.stack([gt[1] + 0.1, gt[0] + 0.2, gt[0] + 0.05, gt[0] + 9.0])
    pred[2, :8] = np.nan  # partial predictions are compared on their joints
    assert sorted(match_persons(pred, gt, max_distance=1.0)) == [(0, 2), (1, 0)]
    assert match_persons(pred[[3]], gt, max_distance=1.0) == []
    assert match_persons(pred[:0], gt, max_distance=1.0) == []


def test_coco_to_campus_and_shelf_heads_as_voxelpose():
    coco = np.zeros((17, 3))
    coco[0] = (0.0, 0.1, 1.7)  # nose
    coco[3], coco[4] = (0.08, 0.0, 1.66), (-0.08, 0.0, 1.66)  # ears -> head centre (0, 0, 1.66)
    coco[5], coco[6] = (0.2, 0.0, 1.46), (-0.2, 0.0, 1.46)  # shoulders -> mid (0, 0, 1.46)
    coco[16] = (7.0, 8.0, 9.0)  # right ankle is Shelf joint 0
    campus = coco17_to_shelf14(coco, "campus")
    np.testing.assert_allclose(campus[12], (0.0, 0.0, 1.56))
    np.testing.assert_allclose(campus[13], (0.0, 0.0, 1.76))
    np.testing.assert_allclose(campus[0], (7.0, 8.0, 9.0))
    np.testing.assert_allclose(campus[9], coco[5])  # Shelf 9 = left shoulder
    shelf = coco17_to_shelf14(coco, "shelf")
    # top: 0.75 * (mid + (nose - mid) * (0.75, 0.75, 1.5)) + 0.25 * campus top
    np.testing.assert_allclose(shelf[13], 0.75 * np.array([0.0, 0.075, 1.46 + 0.36]) + 0.25 * campus[13])
    np.testing.assert_allclose(shelf[12], 0.75 * np.array([0.0, 0.05, 1.58]) + 0.25 * campus[12])
    assert coco17_to_shelf14(np.zeros((4, 2, 17, 3))).shape == (4, 2, 14, 3)
    with pytest.raises(ValueError, match="shelf"):
        coco17_to_shelf14(coco, "panoptic")


def _gt(*frames):
    """(A, F, 14, 3) from per-frame lists of actor poses (None = absent)."""
    actors = len(frames[0])
    out = np.full((actors, len(frames), 14, 3), np.nan)
    for f, poses in enumerate(frames):
        for a, pose in enumerate(poses):
            if pose is not None:
                out[a, f] = pose
    return out


def test_pcp_perfect_and_one_wrong_lower_arm():
    wrong = T_POSE.copy()
    wrong[6, 1] += 0.3  # right wrist 0.3 off: lower arm (0.25 long) mean error 0.15 > 0.125
    result = pcp([T_POSE[None], wrong[None]], _gt([T_POSE], [T_POSE]), actors=(0,))
    assert result.per_actor[0] == pytest.approx(19 / 20)
    assert result.per_group["lower_arms"][0] == pytest.approx(3 / 4)
    assert result.per_group["upper_arms"][0] == pytest.approx(1.0)
    assert result.average == pytest.approx(0.95)
    assert set(result.per_group) == set(PCP_GROUPS)


def test_pcp_threshold_is_inclusive_and_alpha_scales_it():
    edge = T_POSE.copy()
    edge[6, 1] += np.linalg.norm(T_POSE[6] - T_POSE[7])  # mean error = 0.5 x the lower arm's length
    assert pcp([edge[None]], _gt([T_POSE]), actors=(0,)).per_actor[0] == pytest.approx(1.0)
    assert pcp([edge[None]], _gt([T_POSE]), alpha=0.4, actors=(0,)).per_actor[0] == pytest.approx(0.9)


def test_pcp_torso_runs_from_the_mid_hip_to_the_bottom_head():
    moved = T_POSE.copy()
    moved[12, 0] += 0.5  # bottom head 0.5 off: torso (0.6 long) mean error 0.25 <= 0.3; head mean 0.25 > 0.125
    result = pcp([moved[None]], _gt([T_POSE]), actors=(0,))
    assert result.per_group["torso"][0] == pytest.approx(1.0)
    assert result.per_group["head"][0] == pytest.approx(0.0)
    moved[12, 0] += 0.2  # 0.7 off: torso mean error 0.35 > 0.3
    assert pcp([moved[None]], _gt([T_POSE]), actors=(0,)).per_group["torso"][0] == pytest.approx(0.0)


def test_pcp_missing_predictions_are_wrong_and_absent_actors_do_not_count():
    gt = _gt([T_POSE, None], [T_POSE, T_POSE + (3.0, 0.0, 0.0)], [None, T_POSE + (3.0, 0.0, 0.0)])
    predictions = [np.zeros((0, 14, 3)), T_POSE[None], (T_POSE + (3.0, 0.0, 0.0))[None]]
    result = pcp(predictions, gt, actors=(0, 1))
    assert result.frames.tolist() == [2, 2]
    # actor 0: frame 0 has no predictions (all wrong), frame 1 perfect; actor 1: frame 1 is matched to the
    # only prediction (actor 0's, 3 m away: all wrong), frame 2 perfect.
    assert result.per_actor.tolist() == pytest.approx([0.5, 0.5])
    assert result.average == pytest.approx(0.5)


def test_pcp_takes_the_closest_prediction_without_using_it_up():
    near = T_POSE + (0.01, 0.0, 0.0)
    far = T_POSE + (1.0, 0.0, 0.0)
    gt = _gt([T_POSE, T_POSE + (0.02, 0.0, 0.0)])
    result = pcp([np.stack([far, near])], gt, actors=(0, 1))
    assert result.per_actor.tolist() == pytest.approx([1.0, 1.0])  # both actors matched to `near`


def test_pcp_nan_joints_make_their_parts_wrong():
    partial = T_POSE.copy()
    partial[11] = np.nan  # left wrist unknown: left lower arm wrong, the rest right
    result = pcp([partial[None]], _gt([T_POSE]), actors=(0,))
    assert result.per_actor[0] == pytest.approx(0.9)


def test_pcp_averages_over_the_chosen_actors_only():
    gt = _gt([T_POSE, T_POSE + (3.0, 0.0, 0.0), T_POSE + (6.0, 0.0, 0.0), T_POSE + (9.0, 0.0, 0.0)])
    predictions = [np.stack([T_POSE, T_POSE + (3.0, 0.0, 0.0), T_POSE + (6.0, 0.0, 0.0)])]
    result = pcp(predictions, gt)
    assert result.per_actor.tolist() == pytest.approx([1.0, 1.0, 1.0, 0.0])
    assert result.average == pytest.approx(1.0)  # actors 1-3


def test_pcp_needs_one_prediction_entry_per_frame():
    with pytest.raises(ValueError, match="one"):
        pcp([T_POSE[None]], _gt([T_POSE], [T_POSE]))


def test_jdr_of_detections_matches_persons_and_counts_lost_ones_as_missed():
    gt = np.stack([np.full((17, 2), 100.0), np.full((17, 2), 900.0)])
    gt[:, :, 0] += np.arange(17) * 10.0
    gt_valid = np.ones((2, 17), dtype=bool)
    gt_valid[1, 15:] = False  # person B's ankles are outside the image
    head = np.array([20.0, 20.0])
    found = gt[0] + (3.0, 4.0)  # 5 px off: detected (threshold 10 px)
    found[9] += (30.0, 0.0)  # left wrist 30 px off: missed
    conf = np.ones((2, 17))
    conf[1, 10] = 0.0  # right wrist not valid: missed
    false_person = np.full((17, 2), 5000.0)
    rates = jdr_of_detections([(np.stack([false_person, found]), conf, gt, gt_valid, head)])
    assert rates["persons"] == 2 and rates["matched"] == 1
    assert rates["wrists"] == pytest.approx(0.0)
    assert rates["shoulders"] == pytest.approx(2 / 4)  # B is lost
    assert rates["ankles"] == pytest.approx(1.0)  # only A's ankles count
    assert rates["average"] == pytest.approx(15 / 32)
