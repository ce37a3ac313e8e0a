"""Boxes: pairwise IoU and the one greedy non-maximum suppression the detector and the crop tracker share."""
import numpy as np
import pytest
from edgepose.device import boxes as B
from edgepose.device import detector


def test_iou_known_values_and_pairwise_shape():
    a = np.array([[0.0, 0.0, 10.0, 10.0], [0.0, 0.0, 10.0, 10.0]])
    b = np.array([[0.0, 0.0, 10.0, 10.0], [5.0, 0.0, 15.0, 10.0], [20.0, 20.0, 30.0, 30.0]])
    out = B.iou(a, b)
    assert out.shape == (2, 3)
    np.testing.assert_allclose(out[0], [1.0, 50.0 / 150.0, 0.0])
    assert B.iou(np.zeros((0, 4)), b).shape == (0, 3)
    no_area = np.array([[5.0, 5.0, 5.0, 9.0], [np.nan] * 4, [0.0, 0.0, np.inf, 1.0]])
    assert not B.iou(no_area, a).any()
    with pytest.raises(ValueError, match="shape"):
        B.iou(np.zeros((2, 3)), b)


def test_nms_keeps_best_of_overlapping_and_respects_max_count():
    boxes = np.array([[0.0, 0.0, 10.0, 10.0], [1.0, 0.0, 11.0, 10.0], [50.0, 50.0, 60.0, 60.0],
                      [100.0, 0.0, 110.0, 10.0]])
    scores = np.array([0.5, 0.9, 0.7, 0.1])
    assert B.nms(boxes, scores, 0.6).tolist() == [1, 2, 3]
    assert B.nms(boxes, scores, 0.6, max_count=2).tolist() == [1, 2]
    assert B.nms(boxes, scores, 0.95).tolist() == [1, 2, 0, 3]
    assert B.nms(np.zeros((0, 4)), np.zeros(0), 0.5).tolist() == []
    with pytest.raises(ValueError, match="one score per box"):
        B.nms(boxes, scores[:2], 0.5)


def _reference(boxes, scores, threshold):
    """Greedy NMS as textbooks write it: the full IoU matrix, then best first."""
    overlap = B.iou(boxes, boxes)
    keep = []
    for i in sorted(range(len(scores)), key=lambda k: (-scores[k], k)):
        if all(overlap[i, k] <= threshold for k in keep):
            keep.append(i)
    return keep


@pytest.mark.parametrize("seed", range(5))
def test_nms_matches_the_full_matrix_reference_and_is_the_detectors(seed):
    rng = np.random.RandomState(seed)
    corner = rng.uniform(0, 100, size=(40, 2))
    boxes = np.concatenate([corner, corner + rng.uniform(5, 40, size=(40, 2))], axis=1)
    scores = np.round(rng.uniform(size=40), 1)  # ties: the lower index first
    assert B.nms(boxes, scores, 0.4).tolist() == _reference(boxes, scores, 0.4)
    assert detector.nms is B.nms


def test_suppress_asks_only_pairs_with_a_kept_candidate_and_keeps_the_best_first():
    similarity = np.array([[1.0, 0.9, 0.1], [0.9, 1.0, 0.2], [0.1, 0.2, 1.0]])
    asked = []

    def overlap(a, b):
        asked.append((a, b))
        return similarity[a, b]

    assert B.suppress(np.array([0.5, 0.8, 0.7]), overlap, 0.5).tolist() == [1, 2]
    assert all(b in (1, 2) for _, b in asked)   # index 0 was dropped: never compared against
    assert B.suppress(np.array([0.5, 0.8, 0.7]), overlap, 0.95).tolist() == [1, 2, 0]
    assert B.suppress(np.array([0.5, 0.8, 0.7]), overlap, 0.5, max_count=1).tolist() == [1]
