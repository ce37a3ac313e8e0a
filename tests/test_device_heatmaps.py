"""Heatmap post-processing: peaks, quarter-pixel shift, eq. 2 covariances, mapping to image px."""
import numpy as np
import pytest
from edgepose.device import crops as C
from edgepose.device import heatmaps as H
from helpers_device import as_xx_xy_yy, gaussian_map, rotated_cov

HW = (64, 48)
# (sigma_major, sigma_minor, angle) in heatmap px: rotated, anisotropic, from a net's typical 2 px upward.
SHAPES = [(2.0, 1.2, 0.5), (3.0, 1.5, -1.0), (2.5, 2.5, 0.0), (4.0, 2.0, 2.2), (5.0, 1.8, 0.3)]


def _relative_error(estimate, truth):
    return np.linalg.norm(estimate - truth) / np.linalg.norm(truth)


def _stack(maps):
    return np.asarray(maps, dtype=np.float32)[None]


@pytest.mark.parametrize("peak", [1.0, 0.7])
def test_covariance_recovers_rotated_anisotropic_gaussians_within_5_percent(peak):
    covs = [rotated_cov(*shape) for shape in SHAPES]
    centres = [(24.0, 32.0), (10.0, 50.0), (30.0, 20.0), (20.0, 30.0), (25.0, 35.0)]
    heatmaps = _stack([gaussian_map(HW, c, cov, peak) for c, cov in zip(centres, covs)])
    index, refined, value = H.peaks(heatmaps)
    np.testing.assert_allclose(refined[0], centres)
    estimate = H.covariances(heatmaps, index, refined, value)[0]
    for est, cov in zip(estimate, covs):
        assert _relative_error(est, as_xx_xy_yy(cov)) < 0.05
    # Without the threshold's truncation correction the same maps are ~16 % (peak 1) too narrow.
    plain = H.covariances(heatmaps, index, refined, value, truncation_correction=False)[0]
    assert all(_relative_error(est, as_xx_xy_yy(cov)) > 0.1 for est, cov in zip(plain, covs))


def test_covariance_of_off_grid_peaks_is_about_the_detected_peak():
    # Eq. 2 measures the spread about the (quarter-pixel) peak, so an off-grid centre adds d d^T (which the
    # truncation correction scales by 1 / k like the rest, k = 0.842 for peak 1 and threshold 0.05).
    cov = rotated_cov(3.0, 1.5, 0.7)
    centre = np.array([20.3, 30.6])
    heatmaps = _stack([gaussian_map(HW, centre, cov)])
    index, refined, value = H.peaks(heatmaps)
    d = centre - refined[0, 0]
    assert np.all(np.abs(d) > 0.3)
    k = 1 + 0.05 * np.log(0.05) / 0.95
    estimate = H.covariances(heatmaps, index, refined, value)[0, 0]
    assert _relative_error(estimate, as_xx_xy_yy(cov + np.outer(d, d) / k)) < 0.05


def test_covariance_window_and_threshold_limit_the_contributing_pixels():
    heatmaps = np.zeros((1, 1) + HW, dtype=np.float32)
    heatmaps[0, 0, 30, 20] = 1.0
    heatmaps[0, 0, 30, 36] = 0.5   # 16 px right: outside a +-15 window
    heatmaps[0, 0, 30, 22] = 0.04  # below the 0.05 threshold
    index, refined, value = H.peaks(heatmaps)
    cov = H.covariances(heatmaps, index, refined, value, truncation_correction=False)[0, 0]
    np.testing.assert_allclose(cov, [0.0, 0.0, 0.0], atol=1e-12)
    wide = H.covariances(heatmaps, index, refined, value, window=16, truncation_correction=False)[0, 0]
    np.testing.assert_allclose(wide, [0.5 * 16 ** 2 / 1.5, 0.0, 0.0], rtol=1e-6)


def test_peaks_shift_a_quarter_pixel_toward_the_higher_neighbour_and_not_across_the_border():
    heatmaps = np.zeros((1, 3) + HW, dtype=np.float32)
    heatmaps[0, 0, 10, 10], heatmaps[0, 0, 10, 11], heatmaps[0, 0, 9, 10] = 1.0, 0.5, 0.2
    heatmaps[0, 1, 0, 47], heatmaps[0, 1, 1, 47] = 1.0, 0.3
    heatmaps[0, 2, 5, 5] = 0.9
    index, refined, value = H.peaks(heatmaps)
    np.testing.assert_array_equal(index[0], [[10, 10], [47, 0], [5, 5]])
    np.testing.assert_allclose(refined[0], [[10.25, 9.75], [47.0, 0.0], [5.0, 5.0]])
    np.testing.assert_allclose(value[0], [1.0, 1.0, 0.9])


def test_postprocess_round_trip_image_to_heatmap_to_image_is_exact():
    crops = C.crop_boxes(np.array([[300.0, 100.0, 420.0, 400.0], [50.0, 60.0, 150.0, 200.0]]))
    heatmap_from_image = C.crop_affine(crops, (HW[1], HW[0]))
    image_from_heatmap = C.invert_affine(heatmap_from_image)
    # Image joints chosen so that they land on heatmap pixel centres.
    grid = np.array([[[12.0, 20.0], [30.0, 41.0], [24.0, 32.0]], [[5.0, 9.0], [40.0, 60.0], [17.0, 3.0]]])
    joints = C.apply_affine(image_from_heatmap, grid)
    np.testing.assert_allclose(C.apply_affine(heatmap_from_image, joints), grid, atol=1e-9)
    cov_hm = rotated_cov(2.5, 1.5, 0.4)
    heatmaps = np.stack([[gaussian_map(HW, g, cov_hm, 0.9) for g in person] for person in grid])
    heatmaps = heatmaps.astype(np.float32)
    out = H.postprocess(heatmaps, image_from_heatmap)
    np.testing.assert_allclose(out.joints, joints, atol=1e-9)
    np.testing.assert_allclose(out.conf, 0.9, rtol=1e-6)
    # The covariance goes through the linear part: image cov = L C L^T with L the heatmap -> image scale.
    linear = image_from_heatmap[:, :2, :2]
    expected = as_xx_xy_yy(linear[:, None] @ cov_hm @ linear[:, None].transpose(0, 1, 3, 2))
    for est, exp in zip(out.cov.reshape(-1, 3), np.broadcast_to(expected, out.cov.shape).reshape(-1, 3)):
        assert _relative_error(est, exp) < 0.05


def test_postprocess_confidence_validity_and_clipping():
    heatmaps = _stack([gaussian_map(HW, (20, 20), np.eye(2) * 4, p) for p in (0.25, 0.31, 1.7)])
    affine = C.invert_affine(C.crop_affine(np.array([[0.0, 0.0, 48.0, 64.0]]), (48, 64)))
    out = H.postprocess(heatmaps, affine, valid_threshold=0.3)
    np.testing.assert_allclose(out.conf[0], [0.0, 0.31, 1.0], rtol=1e-6)
    assert out.joints.shape == (1, 3, 2) and out.cov.shape == (1, 3, 3)


def test_postprocess_is_the_same_per_crop_and_in_a_batch():
    rng = np.random.RandomState(3)
    heatmaps = rng.uniform(0, 1, (3, 17) + HW).astype(np.float32) ** 8
    crops = C.crop_boxes(rng.uniform(0, 300, (3, 2)).repeat(2, axis=1) + [0, 0, 100, 200])
    affine = C.invert_affine(C.crop_affine(crops, (48, 64)))
    batch = H.postprocess(heatmaps, affine)
    for i in range(3):
        single = H.postprocess(heatmaps[i:i + 1], affine[i:i + 1])
        for a, b in zip(batch, single):
            np.testing.assert_allclose(a[i:i + 1], b)


def test_postprocess_rejects_bad_shapes():
    with pytest.raises(ValueError, match="crops, joints, h, w"):
        H.postprocess(np.zeros((17, 64, 48)), np.zeros((1, 2, 3)))


def _identity_affine():
    return C.invert_affine(C.crop_affine(np.array([[0.0, 0.0, 48.0, 64.0]]), (48, 64)))


def _evidence(conf, cov, gains=None):
    """What the feedback said per joint of one crop: confidences (J,) and heatmap-px covariances (J, 3)."""
    from edgepose.device import feedback as F
    gains = gains or F.FeedbackGains()
    return F.FeedbackJoints(np.asarray(conf, float)[None], np.asarray(cov, float)[None], gains.scale * gains.alpha,
                            gains.scale * gains.beta)


def test_fused_heatmaps_take_the_fused_peak_and_the_detections_spread_and_raise_its_confidence():
    # Detections (sigma 1.5, peaks 0.8 and 0.45) fused with wide feedback blobs (sigma 6, eq. 5): the fused
    # map's own eq. 2 spread is the feedback's, several times the detection's, and both peaks clip to 1;
    # read with `detected`, spread is the detection's and confidence the detection's raised by the feedback
    # (D + share F (1 - D), F = 1 at the blob's centre), so the two views stay distinguishable.
    from edgepose.device import feedback as F
    cov_det = np.eye(2) * 1.5 ** 2
    detected = _stack([gaussian_map(HW, (24.0, 30.0), cov_det, p) for p in (0.8, 0.45)])
    rendered = _stack([gaussian_map(HW, (24.0, 30.0), np.eye(2) * 36.0, 1.0)] * 2)
    fused = F.fuse(detected, rendered, F.FeedbackGains())
    affine = _identity_affine()
    own = H.postprocess(fused, affine)
    read = H.postprocess(fused, affine, detected=detected, feedback=_evidence([1.0, 1.0], [[36.0, 0, 36.0]] * 2))
    np.testing.assert_allclose(read.joints, own.joints)
    np.testing.assert_allclose(own.conf[0], [1.0, 1.0])
    np.testing.assert_allclose(read.conf[0], [0.8 + 0.5 * 0.2, 0.45 + 0.5 * 0.55], rtol=1e-5)
    for cov in read.cov[0]:
        assert _relative_error(cov, as_xx_xy_yy(cov_det)) < 0.1
    # Without the feedback's support at the peak (a crop without feedback) the detection is as it was.
    plain = H.postprocess(detected, affine, detected=detected, feedback=_evidence([0.0, 0.0], [[1.0, 0, 1.0]] * 2))
    np.testing.assert_allclose(plain.conf[0], [0.8, 0.45], rtol=1e-6)
    with pytest.raises(ValueError, match="needs feedback="):
        H.postprocess(fused, affine, detected=detected)


@pytest.mark.parametrize("fb_conf", [1.0, 0.4])
def test_a_joint_only_the_feedback_supports_gets_at_most_its_confidence_and_its_covariance(fb_conf):
    from edgepose.device import feedback as F
    detected = _stack([gaussian_map(HW, (24.0, 30.0), np.eye(2) * 2.0, 0.1)])       # a missed joint
    rendered = _stack([gaussian_map(HW, (26.0, 30.0), np.eye(2) * 9.0, fb_conf)])
    fused = F.fuse(detected, rendered, F.FeedbackGains())
    assert H.postprocess(detected, _identity_affine()).conf[0, 0] == 0.0
    fb_cov = [9.0 + 1.5 ** 2, 0.0, 9.0 + 1.5 ** 2]
    read = H.postprocess(fused, _identity_affine(), detected=detected, feedback=_evidence([fb_conf], [fb_cov]))
    conf = read.conf[0, 0]
    if fb_conf == 1.0:   # the share of the feedback, plus the little the net has there
        assert 0.5 < conf < 0.55
    else:                # below the threshold: absent
        assert conf == 0.0
    assert conf <= fb_conf
    np.testing.assert_allclose(read.cov[0, 0], fb_cov)  # the feedback's own, never 0
    assert abs(read.joints[0, 0, 0] - H.postprocess(fused, _identity_affine()).joints[0, 0, 0]) < 1e-9


def test_detected_spread_is_taken_about_the_fused_peak_so_a_moved_peak_widens_it():
    detected = _stack([gaussian_map(HW, (24.0, 30.0), np.eye(2) * 4.0, 0.8)])
    moved = _stack([gaussian_map(HW, (26.0, 30.0), np.eye(2) * 4.0, 1.0)])   # the feedback moved the peak 2 px
    evidence = _evidence([1.0], [[4.0, 0.0, 4.0]])
    read = H.postprocess(moved, _identity_affine(), detected=detected, feedback=evidence)
    # About a point 2 px off the mean the second moment along x is sigma^2 + 2^2 (up to the threshold's cut).
    assert read.cov[0, 0, 0] > 4.0 + 0.7 * 4.0 and abs(read.cov[0, 0, 2] - 4.0) < 0.5
    with pytest.raises(ValueError, match="do not match"):
        H.postprocess(moved, _identity_affine(), detected=detected[:, :, :32], feedback=evidence)


def test_cov_scale_multiplies_the_image_covariances():
    heatmaps = _stack([gaussian_map(HW, (20, 20), np.diag([4.0, 9.0]), 0.9)])
    plain = H.postprocess(heatmaps, _identity_affine())
    scaled = H.postprocess(heatmaps, _identity_affine(), cov_scale=0.125)
    np.testing.assert_allclose(scaled.cov, 0.125 * plain.cov)
    np.testing.assert_allclose(scaled.joints, plain.joints)
