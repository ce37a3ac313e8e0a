"""The feedback's vectorised steps against straightforward per-crop, per-person, per-joint references on random
inputs: the assignment's one-row shortcut, both readings of the detection in one agreement pass, the mirrored-crop
decision, the detected peaks, and a whole `apply_feedback` whose matching and unflip come out as the references
say."""
import math

import numpy as np
import pytest
from edgepose.device import crops as C
from edgepose.device import feedback as F
from edgepose.proto.joints import FLIP, JOINT_INDEX
from scipy.optimize import linear_sum_assignment

HW = (64, 48)
J = 17
DROPPED_BY_MIRROR = [JOINT_INDEX[name] for name in ("nose", "left_eye", "right_eye", "left_ear", "right_ear",
                                                    "left_hip", "right_hip")]  # a mirrored crop's head and hips


def _reference_agreement(peaks, maps, rows, conf, sigma_px, min_evidence=1.0):
    """joint_agreement (N, P) crop by crop, person by person, joint by joint in Python floats."""
    positions, values = peaks
    n, p = len(positions), len(rows)
    out = np.full((n, p), np.nan)
    for c in range(n):
        m = maps[c]
        for q in range(p):
            total = evidence = 0.0
            for j in range(J):
                x, y = rows[q, j, 0], rows[q, j, 1]
                u = x * m[0, 0] + y * m[1, 0] + m[2, 0]
                v = x * m[0, 1] + y * m[1, 1] + m[2, 1]
                d2 = (u - positions[c, j, 0]) ** 2 + (v - positions[c, j, 1]) ** 2
                weight = min(max(values[c, j], 0.0), 1.0) * conf[q, j]
                total += weight * math.exp(-0.5 * d2 / sigma_px ** 2)
                evidence += weight
            if evidence >= min_evidence:
                out[c, q] = total / evidence
    return out


def _random_case(rng, n, p):
    boxes = C.crop_boxes(np.column_stack([rng.uniform(0, 300, (n, 2)), rng.uniform(350, 600, (n, 2))]))
    image_from_heatmap = C.heatmap_affine(boxes, (192, 256), np.array([[4.0, 0, -0.5], [0, 4.0, -0.5]]),
                                          rng.uniform(-0.6, 0.6, n))
    maps = C.joint_maps(C.invert_affine(image_from_heatmap))
    positions = rng.randint(0, 48, (n, J, 2)).astype(np.float64)
    values = rng.uniform(-0.1, 1.2, (n, J))
    centres = positions[rng.randint(0, n, p)] + rng.normal(0, rng.choice([0.5, 3.0, 10.0]), (p, J, 2))
    joints = C.apply_affine(np.repeat(image_from_heatmap[:1], p, axis=0), centres)
    conf = np.where(rng.rand(p, J) < 0.2, 0.0, rng.uniform(0, 1, (p, J)))
    rows, conf = F.present_feedback(joints, np.tile([50.0, 5.0, 30.0], (p, J, 1)), conf, J)
    return (positions, values), maps, rows, conf


@pytest.mark.parametrize("seed", range(20))
def test_agreement_of_both_readings_in_one_pass_is_each_readings_own(seed):
    rng = np.random.RandomState(seed)
    (positions, values), maps, rows, conf = _random_case(rng, rng.randint(1, 4), rng.randint(1, 4))
    readings = (np.stack([positions, positions[:, list(FLIP)]]), np.stack([values, values[:, list(FLIP)]]))
    both = F.joint_agreement(readings, maps, rows, conf, sigma_px=3.0)
    for side in range(2):
        reference = _reference_agreement((readings[0][side], readings[1][side]), maps, rows, conf, 3.0)
        alone = F.joint_agreement((readings[0][side], readings[1][side]), maps, rows, conf, sigma_px=3.0)
        assert np.array_equal(np.isnan(both[side]), np.isnan(reference))
        np.testing.assert_allclose(np.nan_to_num(both[side]), np.nan_to_num(reference), rtol=1e-12, atol=1e-15)
        np.testing.assert_array_equal(np.where(np.isnan(both[side]), -1.0, both[side]),
                                      np.where(np.isnan(alone), -1.0, alone))


@pytest.mark.parametrize("shape", [(1, 1), (1, 5), (5, 1), (3, 4), (4, 3), (6, 6)])
def test_assign_is_the_solvers_assignment_ties_included(shape):
    rng = np.random.RandomState(sum(shape))
    for _ in range(50):
        cost = rng.choice([0.0, 0.25, 0.5, 2.0], shape)  # few values: many ties
        rows, columns = C.assign(cost)
        expected_rows, expected_columns = linear_sum_assignment(cost)
        np.testing.assert_array_equal(rows, expected_rows)
        np.testing.assert_array_equal(columns, expected_columns)
        assert rows.dtype == columns.dtype == np.int64


def _reference_mirrored(peaks, centres, present, threshold, ratio=0.5):
    positions, values = peaks
    out = []
    for c in range(len(positions)):
        own = swapped = 0.0
        count = 0
        for j, mirror in enumerate(FLIP):
            usable = [values[c, k] > threshold and present[c, k] for k in (j, mirror)]
            if mirror == j or not all(usable):
                continue
            count += 1
            own += math.hypot(*(positions[c, j] - centres[c, j]))
            swapped += math.hypot(*(positions[c, j] - centres[c, mirror]))
        out.append(count >= 4 and swapped < ratio * own)
    return np.array(out)


@pytest.mark.parametrize("seed", range(20))
def test_mirrored_crops_is_the_per_joint_sum_of_distances(seed):
    rng = np.random.RandomState(seed)
    n = rng.randint(1, 5)
    positions = rng.uniform(0, 48, (n, J, 2))
    centres = positions + rng.normal(0, 2.0, positions.shape)
    mirrored = rng.rand(n) < 0.5
    centres[mirrored] = centres[mirrored][:, list(FLIP)]
    values, present = rng.uniform(0, 1, (n, J)), rng.rand(n, J) < 0.8
    decided = F.mirrored_crops((positions, values), centres, present, 0.3)
    np.testing.assert_array_equal(decided, _reference_mirrored((positions, values), centres, present, 0.3))


def test_detected_peaks_are_each_maps_first_maximum():
    rng = np.random.RandomState(3)
    maps = np.round(rng.uniform(0, 1, (3, J) + HW) * 4).astype(np.float32) / 4  # many equal maxima
    positions, values = F.detected_peaks(maps)
    for c in range(3):
        for j in range(J):
            row, column = np.unravel_index(int(np.argmax(maps[c, j])), HW)
            assert tuple(positions[c, j]) == (column, row)
            assert values[c, j] == maps[c, j].max()
    assert positions.dtype == values.dtype == np.float64


def test_apply_feedback_matches_and_unflips_as_the_references_say():
    decisions = np.concatenate([_check_apply_feedback(np.random.RandomState(100 + seed)) for seed in range(12)])
    assert decisions.any() and not decisions.all()  # both kinds of crop were met


def _scene(rng):
    """A random scene of 1 to 3 turned crops: boxes (n, 4), heatmap -> image maps and back (n, 2, 3), each
    joint's centre (n, J, 2) in heatmap px and each pixel's squared distance to it (n, J, h, w)."""
    n = rng.randint(1, 4)
    boxes = C.crop_boxes(np.column_stack([rng.uniform(100, 140, (n, 2)), rng.uniform(300, 340, (n, 2))]))
    image_from_heatmap = C.heatmap_affine(boxes, (192, 256), np.array([[4.0, 0, -0.5], [0, 4.0, -0.5]]),
                                          rng.uniform(-0.4, 0.4, n))
    heatmap_from_image = C.invert_affine(image_from_heatmap)
    centres = rng.uniform(6, 42, (n, J, 2))
    ys, xs = np.mgrid[0:HW[0], 0:HW[1]]
    d2 = (xs - centres[..., :1, None]) ** 2 + (ys - centres[..., 1:, None]) ** 2
    return boxes, image_from_heatmap, heatmap_from_image, centres, d2


def _check_apply_feedback(rng):
    """One random scene's `apply_feedback` against the references; returns which crops were unflipped."""
    boxes, image_from_heatmap, heatmap_from_image, centres, d2 = _scene(rng)
    n = len(boxes)
    heatmaps = (0.9 * np.exp(-d2 / 8.0) + rng.uniform(0, 0.02, d2.shape)).astype(np.float32)
    seen = centres[:, list(FLIP)] if rng.rand() < 0.5 else centres  # the net may see the person mirrored
    joints = C.apply_affine(image_from_heatmap, seen + rng.normal(0, 0.7, centres.shape))
    cov, conf = np.tile([40.0, 5.0, 30.0], (n, J, 1)), np.full((n, J), 0.9)
    gains = F.FeedbackGains()
    applied = F.apply_feedback(heatmaps, boxes, heatmap_from_image, joints, cov, conf, gains, match_sigma=3.0,
                               unflip_threshold=0.3, protect_conf=0.7, min_iou=0.0)
    rows, present_conf = F.present_feedback(joints, cov, conf, J)
    peaks = F.detected_peaks(heatmaps)
    maps = C.joint_maps(heatmap_from_image)
    flipped = (peaks[0][:, list(FLIP)], peaks[1][:, list(FLIP)])
    agreement = np.fmax(_reference_agreement(peaks, maps, rows, present_conf, 3.0),
                        _reference_agreement(flipped, maps, rows, present_conf, 3.0))
    ic, ip = F.match_feedback(boxes, rows[..., :2], present_conf, min_iou=0.0, agreement=agreement)
    expected = np.full(n, -1)
    expected[ic] = ip
    np.testing.assert_array_equal(applied.person, expected)
    centres_seen = np.matmul(rows[expected], maps)[..., :2]
    mirrored = _reference_mirrored(peaks, centres_seen, np.ones((n, J), bool), 0.3) & (expected >= 0)
    detected = heatmaps if applied.detected is None else applied.detected
    for c in range(n):
        swapped = heatmaps[c][list(FLIP)]
        swapped[DROPPED_BY_MIRROR] = 0.0   # a mirrored crop's head and hips are dropped
        np.testing.assert_array_equal(detected[c], swapped if mirrored[c] else heatmaps[c])
    return mirrored


@pytest.mark.parametrize("seed", range(12))
def test_detected_peaks_handed_to_postprocess_and_the_protection_are_those_of_the_maps_fused(seed):
    """The peaks `apply_feedback` hands on are the maxima of the detected maps it fused (mirrored crops' swapped
    ones included), so postprocess reads the same joints with them as without; and a protected joint is one
    whose peak in those maps is clear and far from its feedback, the rest keep the feedback's confidence."""
    rng = np.random.RandomState(200 + seed)
    boxes, image_from_heatmap, heatmap_from_image, centres, d2 = _scene(rng)
    n = len(boxes)
    heatmaps = (rng.uniform(0.2, 1.0, (n, J, 1, 1)) * np.exp(-d2 / 8.0)
                + rng.uniform(0, 0.02, d2.shape)).astype(np.float32)
    seen = centres[:, list(FLIP)] if seed % 2 else centres  # half the scenes seen mirrored
    offsets = rng.normal(0, 0.7, centres.shape) + np.where(rng.rand(n, J, 1) < 0.2, 15.0, 0.0)  # some far off
    joints = C.apply_affine(image_from_heatmap, seen + offsets)
    cov, conf = np.tile([40.0, 5.0, 30.0], (n, J, 1)), rng.uniform(0.5, 1.0, (n, J))
    applied = F.apply_feedback(heatmaps, boxes, heatmap_from_image, joints, cov, conf, F.FeedbackGains(),
                               match_sigma=3.0, unflip_threshold=0.3, protect_conf=0.5, protect_sigmas=3.0,
                               min_iou=0.0)
    used = applied.person >= 0
    assert used.any()
    detected = heatmaps if applied.detected is None else applied.detected
    np.testing.assert_array_equal(applied.joints.detected_peak, detected.reshape(n, J, -1).max(axis=-1))
    from edgepose.device.heatmaps import postprocess
    read = [postprocess(applied.heatmaps, image_from_heatmap, detected=detected, feedback=said, snap_px=2)
            for said in (applied.joints, applied.joints._replace(detected_peak=None))]
    for field in range(3):
        np.testing.assert_array_equal(read[0][field], read[1][field])
    rows, present = F.present_feedback(joints, cov, conf, J)
    maps = C.joint_maps(heatmap_from_image)
    for c in np.flatnonzero(used):
        mapped = np.matmul(rows[applied.person[c]], maps[c])[:, :2]
        mirrored = not np.array_equal(detected[c], heatmaps[c])
        for j in range(J):
            peak = np.unravel_index(int(np.argmax(detected[c, j])), HW)[::-1]
            protected = detected[c, j].max() > 0.5 and math.hypot(*(mapped[j] - peak)) > 9.0
            absent = protected or (mirrored and j in DROPPED_BY_MIRROR)
            assert applied.joints.conf[c, j] == (0.0 if absent else present[applied.person[c], j])
