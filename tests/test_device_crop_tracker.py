"""Crop tracker: detector scheduling, ids kept across detections, keypoint-following crops, drops."""
import numpy as np
import pytest
from edgepose.device import crops as C
from edgepose.device.crop_tracker import NO_FIT, Crops, CropTracker, Following, assign_ids, follow, pose_similarity, select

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


def test_between_detections_the_crop_follows_the_keypoints_as_the_detection_sat_on_them():
    tracker = CropTracker(min_joints=4, prior_weight=0.3)
    detection = tracker.update_detections(np.array([[100.0, 50.0, 200.0, 400.0]]), np.array([0.9]), now_ns=0)
    joints, conf = _skeleton((130.0, 70.0, 190.0, 380.0))
    conf[:3] = 0.1  # unconfident joints do not count ...
    joints[:3] = [900.0, 900.0]  # ... even when far away
    # The first pose in a detection's crop measures how the crop sits on the joints: the same crop again.
    crops = tracker.update_poses(tracker.crops.ids, joints[None], conf[None])
    np.testing.assert_allclose(crops.boxes, detection.boxes)
    assert crops.ids.tolist() == [0] and crops.scores[0] == pytest.approx(0.9)
    # The person walks 30 px right: the crop follows, (1 - prior_weight) of the way per frame, same size.
    joints[3:] += [30.0, 0.0]
    for _ in range(12):
        crops = tracker.update_poses(crops.ids, joints[None], conf[None])
    np.testing.assert_allclose(crops.boxes, detection.boxes + [30.0, 0.0, 30.0, 0.0], atol=1e-4)
    # Without a prior the crop is the fitted joint box at once.
    tracker = CropTracker(prior_weight=0.0)
    tracker.update_detections(np.array([[100.0, 50.0, 200.0, 400.0]]), np.array([0.9]), now_ns=0)
    tracker.update_poses(tracker.crops.ids, joints[None] - [30.0, 0.0], conf[None])
    crops = tracker.update_poses(tracker.crops.ids, joints[None], conf[None])
    np.testing.assert_allclose(crops.boxes, detection.boxes + [30.0, 0.0, 30.0, 0.0])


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
    assert tracker.needs_detection(S // 10)  # a lost person asks for a detection before the period is over
    tracker.update_detections(tracker.crops.boxes, tracker.crops.scores, now_ns=S // 10)
    assert not tracker.needs_detection(S // 5)
    tracker.update_poses(crops.ids, joints[:1], np.zeros((1, J)))
    assert len(tracker.crops.ids) == 0 and tracker.needs_detection(S // 10)


def test_crops_whose_skeletons_agree_are_suppressed_and_capped():
    joints_a, conf_a = _skeleton((100.0, 50.0, 200.0, 400.0), conf=0.9)
    joints_c, conf_c = _skeleton((400.0, 50.0, 500.0, 400.0), conf=0.5)
    last = Crops(np.array([3, 4, 5]), C.crop_boxes(np.array([[100.0, 50.0, 200.0, 400.0]] * 2
                                                           + [[400.0, 50.0, 500.0, 400.0]])), np.ones(3), np.zeros(3))
    joints = np.stack([joints_a, joints_a + 4.0, joints_c])
    conf = np.stack([conf_a, np.full(J, 0.6), conf_c])
    crops = follow(last, joints, conf, np.full((3, 4), np.nan), np.tile(NO_FIT, (3, 1)), np.zeros(3, bool),
                   Following()).crops
    similarity = pose_similarity(joints, conf, 0.3, 0.05, 4)
    assert select(crops, similarity, 0.5).ids.tolist() == [3, 5]
    assert select(crops, similarity, 0.5, max_count=1).ids.tolist() == [3]
    tracker = CropTracker(max_persons=2)
    found = tracker.update_detections(np.array([[0.0, 0.0, 100.0, 300.0], [2.0, 0.0, 102.0, 300.0],
                                                [300.0, 0.0, 400.0, 300.0], [600.0, 0.0, 700.0, 300.0]]),
                                      np.array([0.6, 0.9, 0.8, 0.7]), now_ns=0)
    np.testing.assert_allclose(found.scores, [0.9, 0.8])


# A standing person's 17 COCO joints in its box (x, y in 0..1): nose, eyes, ears, shoulders, elbows, wrists,
# hips, knees, ankles, left then right.
BODY = np.array([[0.5, 0.06], [0.45, 0.04], [0.55, 0.04], [0.4, 0.06], [0.6, 0.06], [0.2, 0.2], [0.8, 0.2],
                 [0.1, 0.37], [0.9, 0.37], [0.05, 0.52], [0.95, 0.52], [0.3, 0.53], [0.7, 0.53], [0.3, 0.76],
                 [0.7, 0.76], [0.3, 0.98], [0.7, 0.98]])


def _person(box):
    x0, y0, x1, y1 = box
    return np.array([x0, y0]) + BODY * [x1 - x0, y1 - y0]


def test_pose_similarity_is_high_for_one_person_low_for_a_neighbour_and_zero_without_common_joints():
    one = _person((100.0, 50.0, 200.0, 400.0))
    conf = np.full((4, J), 0.9)
    conf[3, 4:] = 0.1   # the fourth sees four joints, only one of them (the nose) above the threshold ...
    conf[3, :3] = 0.1
    joints = np.stack([one, one + np.random.RandomState(1).normal(0.0, 3.0, one.shape), one + [60.0, 0.0], one])
    similarity = pose_similarity(joints, conf, 0.3, 0.05, 4)
    assert similarity[0, 1] > 0.8             # 3 px jitter on a 350 px person
    assert similarity[0, 2] < 0.01            # a person 60 px beside it
    assert similarity[0, 3] == 0.0            # ... too few common joints to call it the same
    np.testing.assert_allclose(similarity, similarity.T)
    np.testing.assert_allclose(np.diag(similarity), 1.0)
    assert pose_similarity(joints[:1], conf[:1], 0.3, 0.05, 4).tolist() == [[1.0]]
    assert pose_similarity(joints[:0], conf[:0], 0.3, 0.05, 4).shape == (0, 0)


def test_two_persons_close_together_keep_their_crops_and_two_crops_on_one_person_become_one():
    """Regression: suppression compared the crops (person boxes widened to the aspect and enlarged), so two
    persons whose boxes overlap by IoU 0.3 lost one crop, and two crops on one person below IoU 0.6 both stayed."""
    left, right = np.array([100.0, 50.0, 200.0, 400.0]), np.array([154.0, 50.0, 254.0, 400.0])
    assert C.iou(left[None], right[None])[0, 0] == pytest.approx(0.3, abs=0.01)
    crops = C.crop_boxes(np.stack([left, right]))
    assert C.iou(crops[:1], crops[1:])[0, 0] > 0.7   # their crops overlap far above suppress_iou
    tracker = CropTracker(period_s=10.0)
    found = tracker.update_detections(np.stack([left, right]), np.array([0.9, 0.8]), now_ns=0)
    assert len(found.ids) == 2
    joints = np.stack([_person(left), _person(right)])
    followed = tracker.update_poses(found.ids, joints, np.full((2, J), 0.9))
    assert sorted(followed.ids.tolist()) == sorted(found.ids.tolist())
    # One person, detected twice: whole and upper body (box IoU 0.5, crops 0.5): the pose net finds the same
    # skeleton in both crops, a few px apart; the better scored crop stays.
    upper = np.array([100.0, 50.0, 200.0, 225.0])
    tracker = CropTracker(period_s=10.0)
    found = tracker.update_detections(np.stack([left, upper]), np.array([0.7, 0.8]), now_ns=0)
    assert len(found.ids) == 2 and C.iou(found.boxes[:1], found.boxes[1:])[0, 0] < 0.6
    person = _person(left)
    conf = np.stack([np.full(J, 0.8), np.full(J, 0.9)])
    crops = tracker.update_poses(found.ids[::-1], np.stack([person + 2.0, person]), conf[::-1])
    assert crops.ids.tolist() == [found.ids[1]] and crops.scores[0] == pytest.approx(0.9)


def test_tracker_validates_its_parameters():
    with pytest.raises(ValueError, match="period_s"):
        CropTracker(period_s=0)
    with pytest.raises(ValueError, match="crop.suppress_oks"):
        CropTracker(suppress_oks=1.5)
    with pytest.raises(ValueError, match="crop.oks_sigma"):
        CropTracker(oks_sigma=0.0)


LEGS = [11, 12, 13, 14, 15, 16]  # COCO-17 hips, knees, ankles


def test_a_crop_that_sees_only_the_legs_does_not_close_in_on_them_and_asks_for_a_detection():
    tracker = CropTracker(period_s=10.0, prior_weight=0.3, min_step=0.9)
    tracker.update_detections(np.array([[100.0, 50.0, 200.0, 400.0]]), np.array([0.9]), now_ns=0)
    joints, conf = _skeleton((110.0, 60.0, 190.0, 390.0))
    joints[:, 1] = np.linspace(60.0, 390.0, J)
    joints[LEGS, 1] = np.linspace(250.0, 390.0, len(LEGS))
    conf[:] = 0.05
    conf[LEGS] = 0.9  # the upper body vanished (occluded, or the net lost it)
    height = [tracker.crops.boxes[0, 3] - tracker.crops.boxes[0, 1]]
    for frame in range(1, 4):
        crops = tracker.update_poses(tracker.crops.ids, joints[None], conf[None])
        height.append(crops.boxes[0, 3] - crops.boxes[0, 1])
        assert height[-1] >= 0.9 * height[-2] - 1e-9  # never more than the step
        assert tracker.needs_detection(frame)  # 6 of 17 joints: mean confidence below crop.redetect_conf
    legs_only = C.crop_boxes(C.keypoint_boxes(joints[None], conf[None]))
    assert height[-1] > 1.5 * (legs_only[0, 3] - legs_only[0, 1])
    assert tracker.redetections == 1  # one request until the detector answers it
    tracker.update_detections(np.array([[100.0, 50.0, 200.0, 400.0]]), np.array([0.9]), now_ns=4)
    assert not tracker.needs_detection(5)


def test_the_backends_box_of_the_person_is_the_prior_as_much_as_joints_are_missing():
    tracker = CropTracker(period_s=10.0, prior_weight=0.5, min_size_px=40.0)
    detection = tracker.update_detections(np.array([[100.0, 50.0, 200.0, 400.0]]), np.array([0.9]), now_ns=0)
    joints, conf = _skeleton((130.0, 70.0, 190.0, 380.0))
    tracker.update_poses(tracker.crops.ids, joints[None], conf[None])
    # All joints seen: the joints alone, whatever the backend says.
    prior = C.keypoint_boxes(joints[None], conf[None]) + [40.0, 0.0, 40.0, 0.0]  # the backend: 40 px right
    crops = tracker.update_poses(tracker.crops.ids, joints[None], conf[None], priors=prior)
    np.testing.assert_allclose(crops.boxes, detection.boxes)
    # Five of 17 missing (inside the box, so the joints' box stays): the prior weighs 0.5 * 5 / 17.
    inner = np.argsort(np.abs(joints[:, 0] - 160.0) + np.abs(joints[:, 1] - 225.0))[:5]
    conf[inner] = 0.1
    weight = 0.5 * 5 / 17
    crops = tracker.update_poses(tracker.crops.ids, joints[None], conf[None], priors=prior)
    np.testing.assert_allclose(crops.boxes, detection.boxes + [40.0 * weight, 0.0, 40.0 * weight, 0.0])
    assert not tracker.needs_detection(1)
    crops = tracker.update_poses(crops.ids, joints[None], conf[None], priors=np.full((1, 4), np.nan))
    shift = 40.0 * weight * weight  # without feedback the last box is the prior
    np.testing.assert_allclose(crops.boxes, detection.boxes + [shift, 0.0, shift, 0.0])
    small, small_conf = _skeleton((150.0, 100.0, 160.0, 125.0))
    tracker = CropTracker(period_s=10.0, prior_weight=0.0, min_size_px=40.0)
    tracker.update_detections(np.array([[150.0, 100.0, 160.0, 125.0]]), np.array([0.9]), now_ns=0)
    tracker.update_poses(tracker.crops.ids, small[None], small_conf[None])
    assert tracker.needs_detection(1)
    with pytest.raises(ValueError, match="not among the current crops"):
        tracker.update_poses(np.array([7]), small[None], small_conf[None])
    with pytest.raises(ValueError, match="prior_weight"):
        CropTracker(prior_weight=1.0)
