"""Rotated crops: the affine and its round trip, boxes along a crop's axes, the angle of a skeleton, heatmap
decoding and feedback rendering through one rotated map, and the real models on a rotated real frame."""
import glob
import math
import os

import cv2
import helpers_device_media as media
import numpy as np
import pytest
from edgepose.device import crops as C
from edgepose.device.detector import Detector
from edgepose.device.feedback import render
from edgepose.device.heatmaps import postprocess
from edgepose.device.model_spec import load_model_spec
from edgepose.device.pipeline import CropPoseStage
from edgepose.device.posenet import PoseNet
from edgepose.device.runtime import ModelFiles, open_model
from edgepose.proto.joints import JOINT_INDEX, NUM_JOINTS

J = JOINT_INDEX
ANGLES = np.array([0.0, 0.4, -1.2, math.pi / 2, 3.0])


def rotation(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])  # turns image vectors clockwise on screen by `angle` (y points down)


def test_rotated_affine_sends_the_crop_corners_to_the_output_corners_and_its_up_axis_up():
    boxes = np.tile([[100.0, 50.0, 220.0, 210.0]], (len(ANGLES), 1))
    affine = C.crop_affine(boxes, (48, 64), ANGLES)
    centre, half = np.array([160.0, 130.0]), np.array([60.0, 80.0])
    for i, angle in enumerate(ANGLES):
        turn = rotation(angle)
        corners = centre + (np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half) @ turn.T
        np.testing.assert_allclose(C.apply_affine(affine[i:i + 1], corners[None])[0],
                                   [[-0.5, -0.5], [47.5, -0.5], [47.5, 63.5], [-0.5, 63.5]], atol=1e-9)
        up = affine[i, :, :2] @ np.array([math.sin(angle), -math.cos(angle)])
        assert up[0] == pytest.approx(0.0, abs=1e-12) and up[1] < 0
        bounds = C.turned_bounds(boxes[i:i + 1], ANGLES[i:i + 1])[0]
        np.testing.assert_allclose(bounds, np.concatenate([corners.min(0), corners.max(0)]), atol=1e-9)
    np.testing.assert_allclose(affine[0], C.crop_affine(boxes[:1], (48, 64))[0], atol=1e-12)
    points = np.random.RandomState(0).uniform(0, 300, (len(ANGLES), 17, 2))
    back = C.apply_affine(C.invert_affine(affine), C.apply_affine(affine, points))
    np.testing.assert_allclose(back, points, atol=1e-9)
    with pytest.raises(ValueError, match=r"crop angles must be \(5,\) finite radians"):
        C.crop_affine(boxes, (48, 64), np.full(5, np.nan))


def test_heatmap_affine_follows_the_model_map_then_the_rotated_crop():
    box, angle = np.array([[0.0, 0.0, 192.0, 256.0]]), np.array([0.7])
    input_from_heatmap = np.array([[4.0, 0.0, -0.5], [0.0, 4.0, -0.5]])
    image_from_heatmap = C.heatmap_affine(box, (192, 256), input_from_heatmap, angle)
    k = np.array([[[0.0, 0.0], [10.0, 20.0], [47.0, 63.0]]])
    via_input = C.apply_affine(C.invert_affine(C.crop_affine(box, (192, 256), angle)), 4.0 * k - 0.5)
    np.testing.assert_allclose(C.apply_affine(image_from_heatmap, k), via_input, atol=1e-9)


def upright_skeleton():
    """A standing COCO-17 skeleton about (0, 0), image px (y down)."""
    joints = np.zeros((NUM_JOINTS, 2))
    for name, xy in {"nose": (0, -70), "left_eye": (5, -75), "right_eye": (-5, -75), "left_ear": (10, -72),
                     "right_ear": (-10, -72), "left_shoulder": (20, -50), "right_shoulder": (-20, -50),
                     "left_elbow": (25, -20), "right_elbow": (-25, -20), "left_wrist": (27, 5),
                     "right_wrist": (-27, 5), "left_hip": (12, 10), "right_hip": (-12, 10),
                     "left_knee": (13, 50), "right_knee": (-13, 50), "left_ankle": (14, 90),
                     "right_ankle": (-14, 90)}.items():
        joints[J[name]] = xy
    return joints


def test_angle_of_a_turned_skeleton_and_its_box_along_the_crop_axes():
    upright = upright_skeleton()
    centre = np.array([300.0, 200.0])
    joints = np.stack([centre + upright @ rotation(a).T for a in ANGLES])
    conf = np.ones((len(ANGLES), NUM_JOINTS))
    np.testing.assert_allclose(np.angle(np.exp(1j * (C.crop_angle_from_joints(joints, conf) - ANGLES))), 0,
                               atol=1e-9)
    one_side = conf.copy()
    one_side[:, [J["right_hip"], J["right_shoulder"]]] = 0.0  # only the left side has hip and shoulder
    # That side's own tilt remains (shoulders 8 px wider than hips over 60 px: 0.13 rad), nothing else.
    np.testing.assert_allclose(np.angle(np.exp(1j * (C.crop_angle_from_joints(joints, one_side) - ANGLES))),
                               math.atan2(8, 60), atol=1e-9)
    crossed = conf.copy()
    crossed[:, [J["right_hip"], J["left_shoulder"]]] = 0.0  # a hip and a shoulder, but of different sides
    assert np.isnan(C.crop_angle_from_joints(joints, crossed)).all()
    boxes = C.keypoint_boxes(joints, conf, angles=ANGLES)
    upright_box = C.keypoint_boxes(upright[None], conf[:1])[0]  # (-27, -75, 27, 90)
    middle = (upright_box[:2] + upright_box[2:]) / 2
    for box, angle in zip(boxes, ANGLES):
        np.testing.assert_allclose(box[2:] - box[:2], upright_box[2:] - upright_box[:2], atol=1e-9)
        np.testing.assert_allclose((box[:2] + box[2:]) / 2, centre + rotation(angle) @ middle, atol=1e-9)


def test_postprocess_and_feedback_render_agree_through_a_rotated_crop():
    rng = np.random.RandomState(1)
    boxes = np.array([[100.0, 40.0, 260.0, 253.0]] * 3)
    angles = np.array([0.0, 0.6, -2.0])
    heatmap_from_image = C.crop_affine(boxes, (48, 64), angles)
    image_from_heatmap = C.invert_affine(heatmap_from_image)
    joints_hm = rng.uniform(12, [36, 52], (3, NUM_JOINTS, 2))
    joints = C.apply_affine(image_from_heatmap, joints_hm)
    cov = np.tile([40.0, 12.0, 25.0], (3, NUM_JOINTS, 1))  # image px^2, anisotropic
    cov_hm = C.transform_covariance(heatmap_from_image, cov)
    np.testing.assert_allclose(C.transform_covariance(image_from_heatmap, cov_hm), cov, atol=1e-9)
    # Feedback's rendering: image -> heatmap through the inverse; the sensor's decoding maps it back.
    maps = render(C.apply_affine(heatmap_from_image, joints), cov_hm, np.full((3, NUM_JOINTS), 0.9), (64, 48))
    found = postprocess(maps, image_from_heatmap, cov_threshold=0.01)
    gain = 160.0 / 48  # image px per heatmap px
    assert np.abs(found.joints - joints).max() < 0.5 * gain * math.sqrt(2)  # within the quarter-cell step
    np.testing.assert_allclose(found.cov, cov, rtol=0.15, atol=0.15 * 40)


def rotated_frames():
    """(name, BGR frame) of real persons: the astronaut, and a portrait camera of the recording when fetched."""
    frames = [("astronaut", cv2.imread(media.media("astronaut.png")))]
    videos = sorted(glob.glob(os.path.join(media.ROOT, ".cache", "pose2sim", "videos", "*.mp4")))
    if videos:
        frames.append(("pose2sim", media.video_frame(videos[0], 30)))
    return frames


@pytest.fixture(scope="module")
def real_models():
    directory = media.models_dir()
    detector = Detector(open_model(ModelFiles(directory + "/pose_detection.tflite"), "cpu"),
                        load_model_spec(directory + "/pose_detection.spec.yaml"))
    posenet = PoseNet(open_model(ModelFiles(directory + "/pose_landmark_full.tflite"), "cpu"),
                      load_model_spec(directory + "/pose_landmark_full.spec.yaml"))
    return detector, CropPoseStage(posenet)


def decode(detector, stage, frame, rotate):
    """The sensor's path: detection, crop turned by its angle (or not), pose net, postprocess; and the angle."""
    found = detector.detect(frame)
    box = C.crop_boxes(found.boxes[:1], aspect=stage.aspect)
    angles = found.angles[:1] if rotate else np.zeros(1)
    maps, image_from_heatmap = stage.heatmaps(frame, box, angles)
    decoded = postprocess(maps, image_from_heatmap, valid_threshold=0.0)
    return decoded.joints[0], decoded.conf[0], float(found.angles[0]), box[0, 2] - box[0, 0]


def test_real_person_turned_by_90_degrees_is_decoded_where_the_upright_one_is(real_models):
    detector, stage = real_models
    for name, frame in rotated_frames():
        upright, conf, upright_angle, side = decode(detector, stage, frame, rotate=True)
        turned_frame = cv2.rotate(frame, cv2.ROTATE_90_CLOCKWISE)  # (x, y) -> (H - 1 - y, x)
        expected = np.stack([frame.shape[0] - 1 - upright[:, 1], upright[:, 0]], axis=1)
        turned, turned_conf, turned_angle, _ = decode(detector, stage, turned_frame, rotate=True)
        plain, _, _, _ = decode(detector, stage, turned_frame, rotate=False)
        assert math.degrees(abs(np.angle(np.exp(1j * (turned_angle - upright_angle - math.pi / 2))))) < 10, name
        seen = (conf > 0.5) & (turned_conf > 0.5)
        assert seen.sum() >= 8, name
        error = np.linalg.norm(turned - expected, axis=1)[seen]
        plain_error = np.linalg.norm(plain - expected, axis=1)[seen]
        # Within 2 % of the crop side of the upright decoding (about 2 heatmap cells), and closer than the
        # same crop not turned, which shows the net a lying person.
        assert np.median(error) < 0.02 * side, (name, np.median(error), side)
        assert np.median(error) < np.median(plain_error), (name, np.median(error), np.median(plain_error))


def test_tracker_turns_crops_by_the_detection_then_by_the_skeleton():
    from edgepose.device.crop_tracker import CropTracker

    tracker = CropTracker(aspect=1.0, scale=1.25, rotate=True)
    crops = tracker.update_detections(np.array([[200.0, 100.0, 400.0, 300.0]]), np.array([0.9]), 0,
                                      angles=np.array([0.5]))
    assert crops.angles.tolist() == [0.5]
    joints = (np.array([300.0, 200.0]) + upright_skeleton() @ rotation(1.1).T)[None]
    conf = np.ones((1, NUM_JOINTS))
    followed = tracker.update_poses(crops.ids, joints, conf)
    assert followed.angles[0] == pytest.approx(1.1)
    side = 1.25 * (90 + 75)  # the skeleton's height along the turned crop's own axis, enlarged
    np.testing.assert_allclose(followed.boxes[0, 2:] - followed.boxes[0, :2], [side, side])
    conf[:, [J["left_hip"], J["right_hip"]]] = 0.0  # no torso: the crop keeps its last angle
    assert tracker.update_poses(followed.ids, joints, conf).angles.tolist() == [pytest.approx(1.1)]
    plain = CropTracker(aspect=1.0, rotate=False)
    assert plain.update_detections(crops.boxes, np.array([0.9]), 0, angles=np.array([0.5])).angles.tolist() == [0.0]


@pytest.mark.parametrize("rotate", [True, False])
def test_crop_rotate_reaches_the_tracker(rotate):
    from edgepose.device.app import pipeline_factory
    from edgepose.proto.config import parse_sensor_config

    config = parse_sensor_config("crop: {rotate: %s}\n" % ("true" if rotate else "false"))
    assert pipeline_factory(config)(None, None, 0).tracker.rotate is rotate
