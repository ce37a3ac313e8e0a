"""Crop tracker: detector scheduling, ids kept across detections, keypoint-following crops, drops."""
import numpy as np
import pytest
from edgepose.device import crops as C
from edgepose.device.crop_tracker import Crops, CropTracker, assign_ids, crops_from_keypoints, select

S = 1_000_000_000
J = 17


def _skeleton(box, conf=0.9, rng=np.random.RandomState(0)):
    """Joints spread over a person box (x0, y0, x1, y1), all with confidence `conf`."""
    x0, y0, x1, y1 = box
    joints = np.column_stack([np.linspace(x0, x1, J), np.linspace(y0, y1, J)[rng.permutation(J)]])
    return joints, np.full(J, conf)


def test_detector_runs_when_nothing_is_tracked_when_the_period_elapses_or_the_clock_goes_back():
    tracker = CropTracker(period_s=1.0)
    assert tracker.needs_detection(0)
    tracker.update_detections(np.array([[100.0, 50.0, 200.0, 400.0]]), np.array([0.9]), now_ns=5 * S)
    assert not tracker.needs_detection(5 * S + S // 2)
    assert tracker.needs_detection(6 * S)
    assert tracker.needs_detection(4 * S)
    tracker.update_detections(np.zeros((0, 4)), np.zeros(0), now_ns=6 * S)
    assert tracker.needs_detection(6 * S + 1)


def test_ids_persist_across_detections_and_new_persons_get_new_ids():
    tracker = CropTracker()
    first = tracker.update_detections(np.array([[100.0, 50.0, 200.0, 400.0], [400.0, 60.0, 480.0, 300.0]]),
                                      np.array([0.9, 0.8]), now_ns=0)
    assert sorted(first.ids.tolist()) == [0, 1]
    id_left = first.ids[np.argmin(first.boxes[:, 0])]
    # The left person moved a little, the right one left, a third appeared.
    second = tracker.update_detections(np.array([[560.0, 100.0, 620.0, 300.0], [110.0, 55.0, 210.0, 405.0]]),
                                       np.array([0.7, 0.95]), now_ns=S)
    by_x = dict(zip(np.round(second.boxes[:, 0]).tolist(), second.ids.tolist()))
    assert by_x[min(by_x)] == id_left
    assert by_x[max(by_x)] == 2


def test_assign_ids_uses_iou_matching():
    boxes = np.array([[0.0, 0.0, 10.0, 10.0], [20.0, 0.0, 30.0, 10.0]])
    previous = Crops(np.array([7, 9]), boxes, np.ones(2), np.zeros(2))
    ids, next_id = assign_ids(previous, np.array([[21.0, 0.0, 31.0, 10.0], [50.0, 0.0, 60.0, 10.0]]), 10)
    assert ids.tolist() == [9, 10] and next_id == 11


def test_between_detections_the_crop_follows_the_keypoints():
    tracker = CropTracker(min_joints=4)
    tracker.update_detections(np.array([[100.0, 50.0, 200.0, 400.0]]), np.array([0.9]), now_ns=0)
    joints, conf = _skeleton((130.0, 70.0, 190.0, 380.0))
    conf[:3] = 0.1  # unconfident joints do not count ...
    joints[:3] = [900.0, 900.0]  # ... even when far away
    crops = tracker.update_poses(tracker.crops.ids, joints[None], conf[None])
    box = C.keypoint_boxes(joints[None], conf[None], threshold=0.3)
    np.testing.assert_allclose(crops.boxes, C.crop_boxes(box))
    assert crops.ids.tolist() == [0]
    assert crops.scores[0] == pytest.approx(0.9)


def test_a_person_whose_joints_vanish_is_dropped_until_the_next_detection():
    tracker = CropTracker(min_joints=4)
    tracker.update_detections(np.array([[100.0, 50.0, 200.0, 400.0], [400.0, 60.0, 480.0, 300.0]]),
                              np.array([0.9, 0.8]), now_ns=0)
    joints = np.stack([_skeleton((130.0, 70.0, 190.0, 380.0))[0], _skeleton((410.0, 70.0, 470.0, 290.0))[0]])
    conf = np.full((2, J), 0.9)
    conf[1, 3:] = 0.05  # three confident joints left: fewer than four
    ids = tracker.crops.ids[np.argsort(tracker.crops.boxes[:, 0])]
    crops = tracker.update_poses(ids, joints, conf)
    assert crops.ids.tolist() == [ids[0]]
    assert not tracker.needs_detection(S // 10)
    tracker.update_poses(crops.ids, joints[:1], np.zeros((1, J)))
    assert len(tracker.crops.ids) == 0 and tracker.needs_detection(S // 10)


def test_overlapping_crops_are_suppressed_and_capped():
    joints_a, conf_a = _skeleton((100.0, 50.0, 200.0, 400.0), conf=0.9)
    joints_b, conf_b = _skeleton((104.0, 52.0, 204.0, 402.0), conf=0.6)
    joints_c, conf_c = _skeleton((400.0, 50.0, 500.0, 400.0), conf=0.5)
    crops = crops_from_keypoints(np.array([3, 4, 5]), np.stack([joints_a, joints_b, joints_c]),
                                 np.stack([conf_a, conf_b, conf_c]))
    assert select(crops, max_iou=0.6).ids.tolist() == [3, 5]
    assert select(crops, max_iou=0.6, max_count=1).ids.tolist() == [3]
    tracker = CropTracker(max_persons=2)
    found = tracker.update_detections(np.array([[0.0, 0.0, 100.0, 300.0], [2.0, 0.0, 102.0, 300.0],
                                                [300.0, 0.0, 400.0, 300.0], [600.0, 0.0, 700.0, 300.0]]),
                                      np.array([0.6, 0.9, 0.8, 0.7]), now_ns=0)
    np.testing.assert_allclose(found.scores, [0.9, 0.8])


def test_tracker_validates_its_parameters():
    with pytest.raises(ValueError, match="period_s"):
        CropTracker(period_s=0)
