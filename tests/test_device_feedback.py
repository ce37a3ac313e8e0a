"""Semantic feedback: gains, eq. 5 fusion, freshness, matching, rendering, its effect on detected joints."""
import numpy as np
import pytest
from edgepose.device import crops as C
from edgepose.device import feedback as F
from edgepose.device import heatmaps as H
from edgepose.proto.joints import FLIP, JOINT_INDEX
from helpers_device import as_xx_xy_yy, gaussian_map, rotated_cov

HW = (64, 48)
J = 17


def test_gains_validation_names_the_problem():
    assert F.FeedbackGains(0.15, 0.75).scale == pytest.approx(10.0)
    assert F.FeedbackGains(np.float32(0.1), 0).scale == pytest.approx(1 / 0.9)
    for alpha, beta, message in [(-0.1, 0.5, "alpha"), (0.1, -0.5, "beta"), (float("nan"), 0.5, "alpha"),
                                 ("0.1", 0.5, "alpha"), (True, 0.5, "alpha"), (0.5, 0.5, "alpha \\+ beta < 1"),
                                 (0.3, 0.9, "alpha \\+ beta < 1")]:
        with pytest.raises(ValueError, match=message):
            F.FeedbackGains(alpha, beta)


def test_fuse_matches_eq_5():
    rng = np.random.RandomState(0)
    det = rng.uniform(0, 1, (2, J) + HW).astype(np.float32)
    fb = rng.uniform(0, 1, det.shape).astype(np.float32)
    for alpha, beta in [(0.056, 0.876), (0.15, 0.75), (0.0, 0.0), (0.3, 0.0)]:
        s = 1.0 / (1.0 - alpha - beta)
        literal = s * ((1 - alpha - beta) * det.astype(np.float64) + alpha * fb + beta * fb * det)
        fused = F.fuse(det, fb, F.FeedbackGains(alpha, beta))
        np.testing.assert_allclose(fused, literal, rtol=2e-5, atol=1e-6)
    assert np.all(F.fuse(det, fb, F.FeedbackGains()) >= det)
    np.testing.assert_array_equal(F.fuse(det, np.zeros_like(fb), F.FeedbackGains()), det)


def test_freshness_rejects_old_and_future_feedback():
    now = 10 ** 18
    assert F.is_fresh(now - 500_000_000, now, max_age_s=1.0)
    assert F.is_fresh(now, now, max_age_s=1.0)
    assert not F.is_fresh(now - 1_000_000_001, now, max_age_s=1.0)
    assert not F.is_fresh(now + 1, now, max_age_s=1.0)
    assert F.feedback_age_ns(now - 7, now) == 7


def test_render_is_the_full_covariance_gaussian():
    rng = np.random.RandomState(1)
    centres = rng.uniform(5, 40, (2, 3, 2))
    covs = np.array([[rotated_cov(3, 1, 0.3), rotated_cov(2, 2, 0), rotated_cov(4, 1.5, -1)]] * 2)
    amplitude = np.array([[1.0, 0.5, 0.0], [0.3, 1.0, 1.0]])
    out = F.render(centres, as_xx_xy_yy(covs), amplitude, HW)
    assert out.dtype == np.float32 and out.shape == (2, 3) + HW
    for n in range(2):
        for j in range(3):
            expected = gaussian_map(HW, centres[n, j], covs[n, j], amplitude[n, j])
            np.testing.assert_allclose(out[n, j], expected, atol=1e-6)
    assert np.all(out[0, 2] == 0.0)


def test_heatmap_covariance_maps_floors_and_caps_on_principal_axes():
    crop = np.array([[100.0, 50.0, 292.0, 306.0]])
    affine = C.crop_affine(crop, (48, 64))  # 4 image px per heatmap px
    image_cov = as_xx_xy_yy(rotated_cov(4 * 30.0, 4 * 0.1, 0.6))[None, None]
    out = F.heatmap_covariance(image_cov, affine, sigma_floor=1.5, sigma_cap=10.0)[0, 0]
    full = np.array([[out[0], out[1]], [out[1], out[2]]])
    values, vectors = np.linalg.eigh(full)
    np.testing.assert_allclose(values, [0.1 ** 2 + 1.5 ** 2, 10.0 ** 2], rtol=1e-9)
    np.testing.assert_allclose(abs(vectors[:, 1] @ [np.cos(0.6), np.sin(0.6)]), 1.0, rtol=1e-9)
    with pytest.raises(ValueError, match="sigma_floor"):
        F.heatmap_covariance(image_cov, affine, sigma_floor=0.0)


def _scene():
    """One person's crop, its affine maps, and a feedback skeleton in image px."""
    crop = C.crop_boxes(np.array([[200.0, 60.0, 330.0, 420.0]]))
    heatmap_from_image = C.crop_affine(crop, (HW[1], HW[0]))
    image_from_heatmap = C.invert_affine(heatmap_from_image)
    grid = np.random.RandomState(2).randint(6, 40, (1, J, 2)).astype(np.float64)
    joints = C.apply_affine(image_from_heatmap, grid)
    cov = np.tile(as_xx_xy_yy(rotated_cov(8.0, 5.0, 0.2)), (1, J, 1))
    return crop, heatmap_from_image, image_from_heatmap, grid, joints, cov


def test_feedback_with_the_correct_peak_moves_a_wrong_detected_peak_onto_it():
    crop, heatmap_from_image, image_from_heatmap, grid, fb_joints, fb_cov = _scene()
    # Detection: for a third of the joints a wrong, stronger peak 8 px to the right and a weaker one at the
    # truth; the others right (a detection wrong on every joint would be another person's, see below).
    wrong = grid + [8.0, 0.0]
    wrong[0, 6:] = grid[0, 6:]
    det = np.stack([[0.8 * gaussian_map(HW, w, np.eye(2) * 4) + 0.5 * gaussian_map(HW, g, np.eye(2) * 4)
                     for w, g in zip(wrong[0], grid[0])]]).astype(np.float32)
    before = H.postprocess(det, image_from_heatmap)
    assert np.all(np.abs(C.apply_affine(heatmap_from_image, before.joints) - wrong) <= 0.25 + 1e-9)
    fused = F.fuse_feedback(det, crop, heatmap_from_image, fb_joints, fb_cov, np.full((1, J), 0.9),
                            target_ns=1_000, capture_ns=50_001_000, gains=F.FeedbackGains())
    assert fused.person.tolist() == [0] and fused.age_ns == 50_000_000
    after = H.postprocess(fused.heatmaps, image_from_heatmap)
    # On the feedback's pixel, up to the quarter-pixel shift toward the (wrong) higher neighbour.
    moved = C.apply_affine(heatmap_from_image, after.joints)
    assert np.all(np.abs(moved - grid) <= 0.25 + 1e-9)
    assert np.all(after.conf >= before.conf) and np.all(after.conf <= 1.0)


def test_with_snap_the_feedback_chooses_the_detected_mode_and_the_detection_places_the_joint():
    crop, heatmap_from_image, image_from_heatmap, grid, _, fb_cov = _scene()
    # Detection: for a third of the joints a wrong, stronger mode 6 px right of the truth (near enough to the
    # feedback not to be protected from it) and a weaker one at the truth, the others right; the backend's
    # prediction 1.5 px left of the truth (its own error, which must not come back as a measurement).
    wrong = grid + [6.0, 0.0]
    wrong[0, 6:] = grid[0, 6:]
    det = np.stack([[0.8 * gaussian_map(HW, w, np.eye(2) * 4) + 0.6 * gaussian_map(HW, g, np.eye(2) * 4)
                     for w, g in zip(wrong[0], grid[0])]]).astype(np.float32)
    predicted = C.apply_affine(image_from_heatmap, grid - [1.5, 0.0])
    applied = F.apply_feedback(det, crop, heatmap_from_image, predicted, fb_cov, np.full((1, J), 0.9),
                               F.FeedbackGains())
    read = {snap: H.postprocess(applied.heatmaps, image_from_heatmap, detected=det, feedback=applied.joints,
                                snap_px=snap) for snap in (0, 3)}
    at = {snap: C.apply_affine(heatmap_from_image, joints.joints) for snap, joints in read.items()}
    assert np.all(np.abs(at[3] - grid) <= 0.25 + 1e-9)             # on the detected mode the feedback chose
    assert np.mean(np.abs(at[0] - grid)[..., 0]) > 0.5               # the fused peak: pulled toward the prediction
    assert np.all(read[3].conf >= 0.6 - 1e-6) and np.all(read[3].conf <= 1.0)   # eq. 5 still raises it
    unseen = np.zeros_like(det)  # a joint the net does not see keeps the fused peak (the feedback's) either way
    alone = F.apply_feedback(unseen, crop, heatmap_from_image, predicted, fb_cov, np.full((1, J), 0.9),
                             F.FeedbackGains())
    kept = [H.postprocess(alone.heatmaps, image_from_heatmap, detected=unseen, feedback=alone.joints, snap_px=snap)
            for snap in (0, 3)]
    np.testing.assert_array_equal(kept[0].joints, kept[1].joints)
    np.testing.assert_array_equal(kept[0].cov, kept[1].cov)


@pytest.mark.parametrize("mirrored", [True, False])
def test_a_crop_the_net_saw_mirrored_has_its_sides_swapped_to_the_feedbacks_before_the_fusion(mirrored):
    crop, heatmap_from_image, image_from_heatmap, grid, fb_joints, fb_cov = _scene()
    seen = grid[0][list(FLIP)] if mirrored else grid[0]   # channel j peaks where joint FLIP[j] is
    det = np.stack([[0.8 * gaussian_map(HW, g, np.eye(2) * 4) for g in seen]]).astype(np.float32)
    applied = F.apply_feedback(det, crop, heatmap_from_image, fb_joints, fb_cov, np.full((1, J), 0.9),
                               F.FeedbackGains(), unflip_threshold=0.3)
    dropped = [JOINT_INDEX[name] for name in ("nose", "left_eye", "right_eye", "left_ear", "right_ear",
                                              "left_hip", "right_hip")]
    expected = det[:, list(FLIP)] if mirrored else det
    if mirrored:   # the head and hips a net that got the facing wrong placed from the wrong side: dropped
        expected = expected.copy()
        expected[:, dropped] = 0.0
    np.testing.assert_array_equal(applied.detected, expected)
    joints = H.postprocess(applied.heatmaps, image_from_heatmap, detected=applied.detected, feedback=applied.joints)
    kept_joints = np.setdiff1d(np.arange(J), dropped) if mirrored else np.arange(J)
    offsets = C.apply_affine(heatmap_from_image, joints.joints) - grid
    assert np.all(np.abs(offsets[:, kept_joints]) <= 0.25 + 1e-9)
    assert np.all(joints.conf[:, kept_joints] > 0) and np.all(joints.conf[:, dropped] == 0) == mirrored
    kept = F.apply_feedback(det, crop, heatmap_from_image, fb_joints, fb_cov, np.full((1, J), 0.9), F.FeedbackGains())
    if mirrored:   # unflip_threshold 0: never swapped, so the mirrored detection looks like another person
        assert kept.person.tolist() == [-1] and kept.detected is None
    else:
        np.testing.assert_array_equal(kept.detected, det)


@pytest.mark.parametrize("target_ns, capture_ns", [(0, 1_000_000_001), (2_000, 1_000)])
def test_stale_feedback_changes_nothing(target_ns, capture_ns):
    crop, heatmap_from_image, image_from_heatmap, grid, fb_joints, fb_cov = _scene()
    det = np.stack([[gaussian_map(HW, g + [5.0, 0.0], np.eye(2) * 4, 0.7) for g in grid[0]]])
    det = det.astype(np.float32)
    fused = F.fuse_feedback(det, crop, heatmap_from_image, fb_joints, fb_cov, np.full((1, J), 0.9),
                            target_ns=target_ns, capture_ns=capture_ns, gains=F.FeedbackGains(), max_age_s=1.0)
    assert fused.age_ns is None and fused.person.tolist() == [-1]
    np.testing.assert_array_equal(fused.heatmaps, det)


def test_matching_rejects_low_iou_and_pairs_each_crop_with_its_person():
    crop, heatmap_from_image, _, _, fb_joints, fb_cov = _scene()
    crops = np.concatenate([crop, crop + [400.0, 0.0, 400.0, 0.0]])
    # Person 0 is far from both crops; person 1 sits in crop 0, person 2 overlaps crop 1 by IoU 0.32.
    joints = np.concatenate([fb_joints + [0.0, 900.0], fb_joints, fb_joints + [520.0, 0.0]])
    conf = np.full((3, J), 0.9)
    ic, ip = F.match_feedback(crops, joints, conf, min_iou=0.4)
    assert sorted(zip(ic.tolist(), ip.tolist())) == [(0, 1)]
    ic, ip = F.match_feedback(crops, joints, conf, min_iou=0.2)
    assert sorted(zip(ic.tolist(), ip.tolist())) == [(0, 1), (1, 2)]
    # Joints that are absent (conf 0) do not count toward a person's box.
    conf[1, :-2] = 0.0
    assert F.match_feedback(crops, joints, conf, min_iou=0.4)[0].size == 0


def test_malformed_feedback_is_contained_or_rejected():
    crop, heatmap_from_image, _, grid, fb_joints, fb_cov = _scene()
    det = np.full((1, J) + HW, 0.01, dtype=np.float32)
    fb_joints = fb_joints.copy()
    fb_joints[0, 3] = np.nan
    fused, used, said, _ = F.apply_feedback(det, crop, heatmap_from_image, fb_joints, fb_cov, np.full((1, J), 0.9),
                                         F.FeedbackGains())
    assert np.isfinite(fused).all() and used.tolist() == [0]
    np.testing.assert_array_equal(fused[0, 3], det[0, 3])
    assert said.conf[0, 3] == 0.0 and np.all(np.delete(said.conf[0], 3) == 0.9)
    with pytest.raises(ValueError, match="feedback needs joints"):
        F.apply_feedback(det, crop, heatmap_from_image, fb_joints[:, :5], fb_cov, np.full((1, J), 0.9),
                         F.FeedbackGains())


def test_the_feedback_joints_carry_the_matched_persons_confidence_and_uncapped_floored_covariance():
    crop, heatmap_from_image, _, _, fb_joints, _ = _scene()
    crops = np.concatenate([crop, crop + [900.0, 0.0, 900.0, 0.0]])  # the second crop has no feedback
    det = np.full((2, J) + HW, 0.01, dtype=np.float32)
    fb_cov = np.tile([40000.0, 0.0, 40000.0], (1, J, 1))  # sigma 200 px, ~28 heatmap px: beyond the cap
    affines = np.concatenate([heatmap_from_image, C.crop_affine(crops[1:], (HW[1], HW[0]))])
    conf = np.linspace(0.2, 1.0, J)[None]
    _, used, said, _ = F.apply_feedback(det, crops, affines, fb_joints, fb_cov, conf, F.FeedbackGains(),
                                     sigma_floor=1.5, sigma_cap=10.0)
    assert used.tolist() == [0, -1]
    np.testing.assert_allclose(said.conf, np.concatenate([conf, np.zeros((1, J))]))
    expected = C.transform_covariance(heatmap_from_image, fb_cov) + [1.5 ** 2, 0.0, 1.5 ** 2]
    np.testing.assert_allclose(said.cov[0], expected[0])
    assert said.cov[0, 0, 0] > 10.0 ** 2  # not capped: no more certain than the backend's prediction
    gains = F.FeedbackGains()
    assert (said.additive, said.multiplicative) == pytest.approx((gains.scale * gains.alpha, gains.scale * gains.beta))


def test_a_crowded_crop_gets_the_feedback_of_the_person_its_net_sees_not_of_the_nearest_box():
    # Person A stands in the middle of the crop, person B beside it, overlapping; the net sees B in this crop
    # (its peaks are at B's joints). Box overlap pairs the crop with A; agreement with the detection with B.
    _, _, _, _, a_joints, fb_cov = _scene()
    crop = C.crop_boxes(C.keypoint_boxes(a_joints, np.ones((1, J)), threshold=0.0))
    b_joints = a_joints + [45.0, 0.0]
    heatmap_from_image = C.crop_affine(crop, (HW[1], HW[0]))
    b_grid = C.apply_affine(heatmap_from_image, b_joints)[0]
    det = np.stack([[0.9 * gaussian_map(HW, g, np.eye(2) * 2) for g in b_grid]]).astype(np.float32)
    joints, cov, conf = np.concatenate([a_joints, b_joints]), np.concatenate([fb_cov, fb_cov]), np.full((2, J), 0.9)
    boxes = C.crop_boxes(C.keypoint_boxes(joints, conf, threshold=0.0))
    assert C.iou(crop, boxes)[0, 0] > C.iou(crop, boxes)[0, 1] >= 0.4   # the premise: A's box is the nearer
    by_box = F.apply_feedback(det, crop, heatmap_from_image, joints, cov, conf, F.FeedbackGains(), match_sigma=None)
    assert by_box.person.tolist() == [0]
    # The protection's distance is in match sigmas: without them it is refused, with or without the mirror test.
    for unflip in (0.0, 0.3):
        with pytest.raises(ValueError, match="protect_conf 0.7.*match_sigma"):
            F.apply_feedback(det, crop, heatmap_from_image, joints, cov, conf, F.FeedbackGains(), match_sigma=None,
                             protect_conf=0.7, unflip_threshold=unflip)
    by_joints = F.apply_feedback(det, crop, heatmap_from_image, joints, cov, conf, F.FeedbackGains())
    assert by_joints.person.tolist() == [1]
    maps = C.joint_maps(heatmap_from_image)
    rows = F.present_feedback(joints, cov, conf, J)[0]
    agreement = F.joint_agreement(F.detected_peaks(det), maps, rows, conf, sigma_px=3.0)
    assert agreement[0, 1] > 0.9 and agreement[0, 0] < 0.1
    # Only A's feedback: it disagrees with what the net sees, so it is not fused at all.
    alone = F.apply_feedback(det, crop, heatmap_from_image, a_joints, fb_cov, conf[:1], F.FeedbackGains())
    assert alone.person.tolist() == [-1] and alone.heatmaps is det
    # A detection too faint to say anything (no joint above the noise) leaves the box overlap to decide.
    faint = np.full_like(det, 0.01)
    assert np.isnan(F.joint_agreement(F.detected_peaks(faint), maps, rows, conf, sigma_px=3.0)).all()
    assert F.apply_feedback(faint, crop, heatmap_from_image, joints, cov, conf, F.FeedbackGains()).person.tolist() == [0]


def test_a_joint_the_net_sees_clearly_is_not_moved_onto_a_distant_prediction():
    crop, heatmap_from_image, image_from_heatmap, grid, fb_joints, fb_cov = _scene()
    # The net sees every joint clearly where the feedback is, except joint 3, which it sees clearly 10 px
    # away (the prediction is wrong there, on another person's faint joint) and joint 4, seen weakly 10 px
    # away (an occluded, misplaced peak).
    seen = grid.copy()
    seen[0, 3:5] += [10.0, 0.0]
    amplitude = np.full(J, 0.9)
    amplitude[4] = 0.45
    det = np.stack([[a * gaussian_map(HW, g, np.eye(2) * 3) for a, g in zip(amplitude, seen[0])]]).astype(np.float32)
    det[0, 3] += 0.25 * gaussian_map(HW, grid[0, 3], np.eye(2) * 3).astype(np.float32)
    conf = np.full((1, J), 0.9)
    kwargs = dict(gains=F.FeedbackGains(), protect_conf=0.7)
    applied = F.apply_feedback(det, crop, heatmap_from_image, fb_joints, fb_cov, conf, **kwargs)
    assert applied.person.tolist() == [0]
    assert applied.joints.conf[0, 3] == 0 and np.all(np.delete(applied.joints.conf[0], 3) == 0.9)
    after = C.apply_affine(heatmap_from_image, H.postprocess(applied.heatmaps, image_from_heatmap).joints)[0]
    assert np.all(np.abs(after[3] - seen[0, 3]) <= 0.25 + 1e-9)   # kept where the net saw it
    assert np.all(np.abs(after[4] - grid[0, 4]) <= 0.25 + 1e-9)   # the weak peak is corrected
    unprotected = F.apply_feedback(det, crop, heatmap_from_image, fb_joints, fb_cov, conf, gains=F.FeedbackGains())
    moved = C.apply_affine(heatmap_from_image, H.postprocess(unprotected.heatmaps, image_from_heatmap).joints)[0]
    assert np.all(np.abs(moved[3] - grid[0, 3]) <= 0.25 + 1e-9)   # without: onto the wrong prediction
