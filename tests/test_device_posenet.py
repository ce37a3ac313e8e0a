"""Pose net: quantised and float heatmap models with a channel map, and the real BlazePose landmark model."""
import cv2
import helpers_device_media as media
import helpers_device_tflite as helpers
import numpy as np
import pytest
from edgepose.device import crops as cropping
from edgepose.device import heatmaps as heatmap_post
from edgepose.device.detector import Detector
from edgepose.device.model_spec import load_model_spec, parse_model_spec
from edgepose.device.posenet import PoseNet
from edgepose.device.runtime import ModelError, ModelFiles, open_model
from edgepose.proto.joints import JOINT_INDEX, NUM_JOINTS

CHANNELS = [4, 3, 2, 1, 0] + [-1] * 11 + [0]  # COCO-17 joint -> model channel; -1: the model has no such joint


def tiny_spec(activation="none", channels=CHANNELS):
    return parse_model_spec({
        "kind": "pose", "name": "tiny-pose", "input": {"height": 8, "width": 6, "range": [0.0, 1.0]},
        "heatmap": {"output": "heatmaps", "activation": activation, "channels": list(channels)}})


def crops_bgr(count, seed=0):
    return np.random.RandomState(seed).randint(0, 256, size=(count, 8, 6, 3)).astype(np.uint8)


def as_input(posenet, crops):
    """What the crop warp hands over: the model's channel order and range, quantised with its parameters."""
    table = posenet.model.pixel_table(posenet.pixel_range)
    return table[crops[..., ::-1] if posenet.rgb else crops]


def test_int8_heatmaps_are_dequantised_and_mapped_to_coco17(tmp_path):
    model = open_model(ModelFiles(helpers.write(tmp_path, "pose_int8.tflite", helpers.quantised_heatmap_model((8, 6)))))
    posenet = PoseNet(model, tiny_spec())
    assert posenet.input_quant == (pytest.approx(helpers.IN_SCALE), helpers.IN_ZP, np.int8)
    crops = crops_bgr(3)
    heatmaps = posenet.run(as_input(posenet, crops))
    assert heatmaps.shape == (3, 4, 3, NUM_JOINTS) and heatmaps.dtype == np.float32
    assert posenet.heatmap_hw == (4, 3)
    reference = helpers.quantised_heatmap_reference(crops[..., ::-1] / 255.0)
    present = np.array(CHANNELS) >= 0
    want = reference[..., np.array(CHANNELS)[present]]
    assert np.abs(heatmaps[..., present] - want).max() <= helpers.OUT_SCALE / 2 + 1e-6
    assert not heatmaps[..., ~present].any()
    # Real-valued input (no table) is quantised by the runtime and gives the same maps.
    np.testing.assert_array_equal(posenet.run((crops[..., ::-1] / 255.0).astype(np.float32)), heatmaps)


def test_float_logit_heatmaps_get_the_sigmoid(tmp_path):
    weights = np.array([[4.0, 0, 0], [0, -4.0, 0], [1.0, 1.0, 1.0]])
    bias = np.array([-2.0, 1.0, -1.5])
    content = helpers.conv_heatmap_model((8, 6), weights, bias, 2)
    model = open_model(ModelFiles(helpers.write(tmp_path, "pose_float.tflite", content)))
    channels = [0, 1, 2] + [-1] * 14
    posenet = PoseNet(model, tiny_spec("sigmoid", channels))
    assert posenet.input_quant is None
    crops = crops_bgr(2, seed=1)
    heatmaps = posenet.run(as_input(posenet, crops))
    logits = (crops[..., ::-1] / 255.0)[:, ::2, ::2] @ weights.T + bias
    np.testing.assert_allclose(heatmaps[..., :3], 1 / (1 + np.exp(-logits)), atol=1e-5)


def test_bad_channel_map_and_crop_size_are_errors(tmp_path):
    model = open_model(ModelFiles(helpers.write(tmp_path, "pose_int8.tflite", helpers.quantised_heatmap_model((8, 6)))))
    with pytest.raises(ModelError, match="channel 7 but heatmaps has 5 channels"):
        PoseNet(model, tiny_spec(channels=[7] + [0] * 16))
    posenet = PoseNet(model, tiny_spec())
    with pytest.raises(ModelError, match=r"takes crops \(N, 8, 6, 3\)"):
        posenet.run(np.zeros((1, 6, 8, 3), np.uint8))


def real_joints(posenet, image, box):
    """The sensor's path for one person: crop box, warp (crops.preprocess), pose net, heatmap_post.postprocess."""
    in_h, in_w = posenet.input_hw
    crop = cropping.crop_boxes(box[None], aspect=in_w / float(in_h), scale=1.25)
    quant = cropping.Quantisation(*posenet.input_quant) if posenet.input_quant else None
    tensor, _ = cropping.preprocess(image, crop[0], posenet.input_hw, quant=quant, pixel_range=posenet.pixel_range,
                                 rgb=posenet.rgb)
    maps = posenet.run(tensor)
    assert maps.shape == (1,) + posenet.heatmap_hw + (NUM_JOINTS,)
    assert 0.0 <= maps.min() and maps.max() <= 1.0
    image_from_heatmap = cropping.heatmap_affine(crop, (in_w, in_h), posenet.input_from_heatmap)
    found = heatmap_post.postprocess(np.ascontiguousarray(maps.transpose(0, 3, 1, 2)), image_from_heatmap,
                                 valid_threshold=0.0)
    return found.joints[0], found.conf[0]


@pytest.fixture(scope="module")
def real_models():
    directory = media.models_dir()
    detector = Detector(open_model(ModelFiles(directory + "/pose_detection.tflite"), "cpu"),
                        load_model_spec(directory + "/pose_detection.spec.yaml"), score_threshold=0.5, nms_iou=0.3)
    posenet = PoseNet(open_model(ModelFiles(directory + "/pose_landmark_full.tflite"), "cpu"),
                      load_model_spec(directory + "/pose_landmark_full.spec.yaml"))
    return detector, posenet


def test_real_pose_net_on_the_astronaut(real_models):
    detector, posenet = real_models
    image = cv2.imread(media.media("astronaut.png"))
    box = detector.detect(image).boxes[0]
    joints, peak = real_joints(posenet, image, box)
    j = JOINT_INDEX
    upper = [j[n] for n in ("nose", "left_eye", "right_eye", "left_shoulder", "right_shoulder")]
    assert peak[upper].min() > 0.5  # the head and shoulders are in the photo and confident
    inside = (joints[:, 0] > box[0]) & (joints[:, 0] < box[2]) & (joints[:, 1] > box[1]) & (joints[:, 1] < box[3])
    assert inside.all()
    nose_y = joints[j["nose"], 1]
    shoulders_y = joints[[j["left_shoulder"], j["right_shoulder"]], 1].mean()
    hips_y = joints[[j["left_hip"], j["right_hip"]], 1].mean()
    assert nose_y < shoulders_y < hips_y
    # Facing the camera: her left shoulder is on the image's right.
    assert joints[j["left_shoulder"], 0] > joints[j["nose"], 0] > joints[j["right_shoulder"], 0]


@pytest.mark.parametrize("frame_index", [530, 540])
def test_real_pose_net_on_vtest_pedestrians(real_models, frame_index):
    detector, posenet = real_models
    frame = media.video_frame(media.media("vtest.avi"), frame_index)
    box = detector.detect(frame).boxes[0]
    joints, _ = real_joints(posenet, frame, box)
    assert ((joints > box[:2]) & (joints < box[2:])).all()
    j = JOINT_INDEX
    height = [joints[j["nose"], 1]] + [joints[[j[s + n] for s in ("left_", "right_")], 1].mean()
                                       for n in ("shoulder", "hip", "ankle")]
    assert height == sorted(height), "nose, shoulders, hips, ankles not top to bottom: %s" % np.round(height)
