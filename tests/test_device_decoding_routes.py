"""The sensor's fast routes give what the plain definitions give: the crop maps composed in Python floats against
3x3 matrix algebra, the net's heatmaps turned channel-first by OpenCV against numpy's moveaxis, and the
board's argmax route (numpy before 1.22) against numpy's argmax, on the real pose net's heatmaps of real frames
with feedback fused in, and on maps with ties."""
import helpers_device_media as media
import numpy as np
import pytest
from edgepose.device import argmax as A
from edgepose.device import crops as C
from edgepose.device import heatmaps as H
from edgepose.device.detector import Detector
from edgepose.device.feedback import FeedbackGains, apply_feedback
from edgepose.device.model_spec import load_model_spec
from edgepose.device.pipeline import CropPoseStage, channels_first
from edgepose.device.posenet import PoseNet
from edgepose.device.runtime import ModelFiles, open_model

BOXES = np.array([[100.0, 50.0, 220.0, 210.0], [-30.0, 400.0, 90.0, 560.0], [5.0, 6.0, 7.5, 9.0]])
ANGLES = np.array([0.3, -2.5, np.pi])


def homogeneous(affine):
    """(N, 2, 3) affine maps as (N, 3, 3) matrices."""
    out = np.zeros((len(affine), 3, 3))
    out[:, :2], out[:, 2, 2] = affine, 1.0
    return out


def test_crop_maps_match_the_matrix_definitions():
    input_from_heatmap = np.array([[4.0, 0.0, 1.5], [0.0, 4.0, 1.5]])
    for angles in (None, ANGLES):
        turn = np.zeros(len(BOXES)) if angles is None else angles
        cos, sin = np.cos(turn), np.sin(turn)
        size = BOXES[:, 2:] - BOXES[:, :2]
        centre = (BOXES[:, :2] + BOXES[:, 2:]) / 2
        # image -> input: move the centre to the origin, turn by -angle, scale to 192 x 256 px, centre there
        scale = np.array([np.diag([192.0 / w, 256.0 / h, 1.0]) for w, h in size])
        rotate = np.array([[[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]] for c, s in zip(cos, sin)])
        shift = np.array([[[1.0, 0.0, -x], [0.0, 1.0, -y], [0.0, 0.0, 1.0]] for x, y in centre])
        to_output = np.array([[1.0, 0.0, 95.5], [0.0, 1.0, 127.5], [0.0, 0.0, 1.0]])
        crop = to_output @ scale @ rotate @ shift
        np.testing.assert_allclose(C.crop_affine(BOXES, (192, 256), angles), crop[:, :2], rtol=0, atol=1e-12)
        wanted = np.linalg.inv(crop) @ homogeneous(input_from_heatmap[None])
        got = C.heatmap_affine(BOXES, (192, 256), input_from_heatmap, angles)
        np.testing.assert_allclose(got, wanted[:, :2], rtol=1e-13, atol=1e-12)
        np.testing.assert_allclose(homogeneous(C.invert_affine(got)), np.linalg.inv(wanted), rtol=1e-12, atol=1e-12)
    stacked = C.crop_affine(BOXES, (48, 64), ANGLES).reshape(3, 1, 2, 3)
    np.testing.assert_allclose(C.invert_affine(stacked)[:, 0], C.invert_affine(stacked[:, 0]), rtol=0, atol=0)
    with pytest.raises(ValueError, match=r"crops need a finite positive width and height, got \[\[1.0, 2.0, 1.0, 5.0\]\]"):
        C.heatmap_affine(np.array([[1.0, 2.0, 1.0, 5.0]]), (192, 256), input_from_heatmap)
    with pytest.raises(ValueError, match=r"affine maps must have shape \(\.\.\., 2, 3\), got \(2, 2\)"):
        C.invert_affine(np.eye(2))


def test_argmax_routes_agree_on_ties_and_plateaus(monkeypatch):
    rng = np.random.RandomState(3)
    maps = rng.uniform(0, 1, (5, 17, 64, 48)).astype(np.float32)
    maps[0] = 0.0                                   # all equal: the first pixel
    maps[1, :, 10, 5] = maps[1, :, 40, 2] = 2.0     # two equal peaks on different rows: the upper
    maps[2, :, 7, 30] = maps[2, :, 7, 3] = 2.0      # two equal peaks on one row: the left
    maps[3, :, 63, 47] = 2.0                        # the last pixel
    for dtype in (np.float32, np.float64, np.int32):
        flat = maps.astype(dtype).reshape(-1, 64 * 48)
        monkeypatch.setattr(A, "_VECTORISED_ARGMAX", False)
        board = A.first_argmax(flat, 64, 48)
        monkeypatch.setattr(A, "_VECTORISED_ARGMAX", True)
        np.testing.assert_array_equal(board, flat.argmax(axis=1))
        np.testing.assert_array_equal(A.first_argmax(flat, 64, 48), flat.argmax(axis=1))


@pytest.fixture(scope="module")
def real_heatmaps():
    """The real pose net's heatmaps (N, h, w, 17) of the detector's turned crops on real frames, their crops,
    angles and the stage that made them."""
    directory = media.models_dir()
    detector = Detector(open_model(ModelFiles(directory + "/pose_detection.tflite"), "cpu"),
                        load_model_spec(directory + "/pose_detection.spec.yaml"), score_threshold=0.5, nms_iou=0.3)
    stage = CropPoseStage(PoseNet(open_model(ModelFiles(directory + "/pose_landmark_full.tflite"), "cpu"),
                                  load_model_spec(directory + "/pose_landmark_full.spec.yaml")))
    raw, boxes, angles = [], [], []
    for index in (530, 540, 560, 600):
        frame = media.video_frame(media.media("vtest.avi"), index)
        found = detector.detect(frame)
        if len(found.boxes) == 0:
            continue
        crop = C.crop_boxes(found.boxes[:2], aspect=stage.aspect)
        tensors = [C.preprocess(frame, box, stage.posenet.input_hw, quant=stage._quant, rgb=stage.posenet.rgb,
                                pixel_range=stage.posenet.pixel_range, angle=angle)[0]
                   for box, angle in zip(crop, found.angles[:2].tolist())]
        raw.append(stage.posenet.run(np.concatenate(tensors)))
        boxes.append(crop)
        angles.append(found.angles[:2])
    return np.concatenate(raw), np.concatenate(boxes), np.concatenate(angles), stage


def test_real_heatmaps_decode_the_same_on_both_argmax_routes(real_heatmaps, monkeypatch):
    raw, boxes, angles, stage = real_heatmaps
    assert len(boxes) >= 3 and np.abs(angles).max() > 0.01  # several persons, turned crops
    maps = channels_first(raw)
    assert maps.flags.c_contiguous
    np.testing.assert_array_equal(maps, np.moveaxis(raw, -1, 1))
    height, width = stage.posenet.input_hw
    image_from_heatmap = C.heatmap_affine(boxes, (width, height), stage.posenet.input_from_heatmap, angles)
    plain = H.postprocess(maps, image_from_heatmap)
    said = plain.joints + np.random.RandomState(0).normal(0, 4.0, plain.joints.shape)
    applied = apply_feedback(maps, boxes, C.invert_affine(image_from_heatmap), said,
                             np.tile([60.0, 10.0, 40.0], plain.conf.shape + (1,)), np.full(plain.conf.shape, 0.8),
                             FeedbackGains())
    assert (applied.person >= 0).sum() >= 2  # feedback fused into most crops
    fused = H.postprocess(applied.heatmaps, image_from_heatmap, detected=maps, feedback=applied.joints)
    monkeypatch.setattr(A, "_VECTORISED_ARGMAX", not A._VECTORISED_ARGMAX)
    for again, before in ((H.postprocess(maps, image_from_heatmap), plain),
                          (H.postprocess(applied.heatmaps, image_from_heatmap, detected=maps,
                                         feedback=applied.joints), fused)):
        for field, value in zip(again, before):
            np.testing.assert_array_equal(field, value)
    assert (plain.conf > 0).sum() > 0.5 * plain.conf.size  # real persons: most joints found
