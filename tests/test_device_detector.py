"""Person detector: both output conventions on tiny models run by the real interpreter, and the real BlazePose
detector on real images."""
import helpers_device_media as media
import helpers_device_tflite as helpers
import numpy as np
import pytest
from edgepose.device.detector import Detector, fit_to_input, generate_anchors, to_image_px
from edgepose.device.model_spec import SpecError, load_model_spec, parse_model_spec
from edgepose.device.models_fetch import DETECTOR_SPEC
from edgepose.device.runtime import ModelError, ModelFiles, open_model

RAW_HW = (4, 6)  # input of the tiny raw SSD: 4 * 6 * 3 values = 8 anchors x (8 regressors + 1 logit)
RAW_SPEC = {
    "kind": "detector", "name": "tiny-raw",
    "input": {"height": 4, "width": 6, "range": [-128.0, 127.0], "colour": "rgb"},  # pixel p -> p - 128
    "decoder": "anchors", "outputs": {"boxes": "regressors", "scores": "classificators"},
    "anchors": {"num_layers": 2, "strides": [2, 4], "aspect_ratios": [1.0], "min_scale": 0.2, "max_scale": 0.6,
                "fixed_anchor_size": True, "interpolated_scale_aspect_ratio": 0.0},
    "decoding": {"num_boxes": 8, "num_coords": 8, "keypoint_coord_offset": 4, "num_keypoints": 2,
                 "x_scale": 100.0, "y_scale": 100.0, "w_scale": 50.0, "h_scale": 50.0},
}


def raw_anchor_centres():
    """Anchor centres of RAW_SPEC by the SSD grid rule: stride 2 -> 2 x 3 cells, stride 4 -> 1 x 2 cells."""
    fine = [((c + 0.5) / 3, (r + 0.5) / 2) for r in range(2) for c in range(3)]
    return np.array(fine + [((c + 0.5) / 2, 0.5) for c in range(2)])


def raw_image(values):
    """BGR uint8 frame whose RGB pixels minus 128 are the model's raw outputs (8 anchors x 9 values)."""
    rgb = (np.asarray(values, dtype=np.float64) + 128).astype(np.uint8).reshape(RAW_HW + (3,))
    return np.ascontiguousarray(rgb[..., ::-1])


@pytest.fixture
def raw_detector_parts(tmp_path):
    path = helpers.write(tmp_path, "raw_ssd.tflite", helpers.raw_ssd_model(RAW_HW, 8, 8))
    return open_model(ModelFiles(path), "cpu")


def raw_outputs():
    values = np.zeros((8, 9))
    values[:, 8] = -100.0  # logits: nothing scores
    values[4] = [10, -20, 40, 30, 0, 0, 0, -25, 50]  # x, y, w, h, kp0 x, y, kp1 x, y, logit
    values[1] = [0, 0, 20, 20, 0, 0, 0, 0, 0]  # score sigmoid(0) = 0.5
    values[3] = [60, -20, 40, 30, 0, 0, 0, 0, 2]  # overlaps anchor 4's box by IoU 0.6, lower score
    return values


def expected_box(values, anchor, width, height):
    """Decoded box of one anchor in frame px for a frame fitted to the input by a pure scale."""
    cx, cy = raw_anchor_centres()[anchor]
    x, y, w, h = values[anchor, :4]
    cx, cy, w, h = cx + x / 100.0, cy + y / 100.0, w / 50.0, h / 50.0
    return np.array([(cx - w / 2) * width, (cy - h / 2) * height, (cx + w / 2) * width, (cy + h / 2) * height]) - 0.5


@pytest.mark.parametrize("upscale", [1, 5])
def test_raw_ssd_decoding_against_anchors(raw_detector_parts, upscale):
    spec = parse_model_spec(RAW_SPEC)
    detector = Detector(raw_detector_parts, spec, score_threshold=0.4, nms_iou=0.4)
    values = raw_outputs()
    frame = np.repeat(np.repeat(raw_image(values), upscale, axis=0), upscale, axis=1)  # INTER_AREA undoes it
    found = detector.detect(frame)
    width, height = RAW_HW[1] * upscale, RAW_HW[0] * upscale
    assert found.scores == pytest.approx([1.0, 0.5], abs=1e-6)  # anchor 3 is suppressed by anchor 4
    np.testing.assert_allclose(found.boxes[0], expected_box(values, 4, width, height), atol=1e-4)
    np.testing.assert_allclose(found.boxes[1], expected_box(values, 1, width, height), atol=1e-4)
    centre = raw_anchor_centres()[4]
    np.testing.assert_allclose(found.keypoints[0, 0], centre * [width, height] - 0.5, atol=1e-4)
    np.testing.assert_allclose(found.keypoints[0, 1], (centre + [0, -0.25]) * [width, height] - 0.5, atol=1e-4)


def test_thresholds_and_nms_are_parameters(raw_detector_parts):
    spec = parse_model_spec(RAW_SPEC)
    frame = raw_image(raw_outputs())
    assert len(Detector(raw_detector_parts, spec, score_threshold=0.6, nms_iou=0.7).detect(frame).scores) == 2
    assert len(Detector(raw_detector_parts, spec, score_threshold=0.6, nms_iou=0.5).detect(frame).scores) == 1
    assert len(Detector(raw_detector_parts, spec, score_threshold=0.99).detect(frame).scores) == 1
    with pytest.raises(ValueError, match="score_threshold"):
        Detector(raw_detector_parts, spec, score_threshold=1.5)
    with pytest.raises(ValueError, match="HxWx3 uint8 BGR frame, got float64"):
        Detector(raw_detector_parts, spec).detect(frame / 255.0)


def test_spec_that_does_not_fit_the_model(raw_detector_parts):
    # Two anchors per cell: 2 x 3 cells at stride 2, 1 x 1 at stride 8.
    with pytest.raises(SpecError, match="anchors make 14 boxes but decoding.num_boxes is 8"):
        Detector(raw_detector_parts, parse_model_spec(dict(RAW_SPEC, anchors=dict(
            RAW_SPEC["anchors"], interpolated_scale_aspect_ratio=1.0, strides=[2, 8]))))
    decoding = dict(RAW_SPEC["decoding"], num_coords=6, num_keypoints=1)
    with pytest.raises(ModelError, match="output regressors has 64 values but spec tiny-raw expects 48"):
        Detector(raw_detector_parts, parse_model_spec(dict(RAW_SPEC, decoding=decoding)))


def test_person_box_from_keypoints(raw_detector_parts):
    spec_dict = dict(RAW_SPEC, person_box={"source": "keypoints", "centre_keypoint": 0, "scale_keypoint": 1})
    detector = Detector(raw_detector_parts, parse_model_spec(spec_dict), score_threshold=0.9)
    found = detector.detect(raw_image(raw_outputs()))
    centre = raw_anchor_centres()[4] * [6, 4] - 0.5
    radius = 0.25 * 4  # kp1 is 0.25 of the input height above kp0
    np.testing.assert_allclose(found.boxes, [np.concatenate([centre - radius, centre + radius])], atol=1e-4)


PP_HW = (4, 7)  # 12 anchors x (4 encodings + 3 class logits: background, person, other)
PP_ANCHORS = [[0.25 + 0.5 * (i // 6), (i % 6 + 0.5) / 6, 0.3, 0.2] for i in range(12)]  # y, x, h, w
PP_SPEC = {
    "kind": "detector", "name": "tiny-postprocess",
    "input": {"height": 4, "width": 7, "range": [-12.8, 12.7], "colour": "bgr", "resize": "stretch"},
    "decoder": "postprocess", "outputs": {"boxes": 0, "classes": 1, "scores": 2, "count": 3}, "person_class": 0,
}


def test_postprocess_ssd_person_class_and_boxes(tmp_path):
    path = helpers.write(tmp_path, "pp_ssd.tflite", helpers.postprocess_ssd_model(PP_HW, PP_ANCHORS, 2, (10, 10, 5, 5)))
    model = open_model(ModelFiles(path), "cpu")
    values = np.zeros((12, 7))
    values[:, 4:] = -10.0
    values[5, 5] = 10.0  # person
    values[7, 6] = 10.0  # the other class
    values[9, 5] = 0.5  # person, sigmoid(0.5) = 0.62
    frame = np.round((values + 12.8) * 10).astype(np.uint8).reshape(PP_HW + (3,))

    def box(i):
        y, x, h, w = PP_ANCHORS[i]
        return np.array([(x - w / 2) * 7, (y - h / 2) * 4, (x + w / 2) * 7, (y + h / 2) * 4]) - 0.5

    found = Detector(model, parse_model_spec(PP_SPEC), score_threshold=0.5).detect(frame)
    assert found.scores == pytest.approx([1 / (1 + np.exp(-10)), 1 / (1 + np.exp(-0.5))], abs=1e-4)
    np.testing.assert_allclose(found.boxes, [box(5), box(9)], atol=1e-4)
    assert found.keypoints.shape == (2, 0, 2)
    other = parse_model_spec(dict(PP_SPEC, person_class=1))
    np.testing.assert_allclose(Detector(model, other, score_threshold=0.5).detect(frame).boxes, [box(7)], atol=1e-4)


def test_letterbox_maps_back_to_frame_pixels():
    frame = np.zeros((100, 50, 3), np.uint8)
    frame[30:50, 10:20] = 255  # pixel edges x 9.5 .. 19.5, y 29.5 .. 49.5
    canvas, fit = fit_to_input(frame, (224, 224), "letterbox")
    rows, cols = np.nonzero(canvas[..., 0] > 127)
    edges = np.array([[cols.min(), rows.min()], [cols.max() + 1, rows.max() + 1]]) / 224.0
    np.testing.assert_allclose(to_image_px(edges, fit, (224, 224)), [[9.5, 29.5], [19.5, 49.5]], atol=0.5)
    assert canvas[:, :50].max() == 0 and canvas[:, -50:].max() == 0  # centred padding left and right


def test_blazepose_anchor_layout():
    spec = parse_model_spec(DETECTOR_SPEC)
    anchors = generate_anchors(spec.anchors, (224, 224))
    assert anchors.shape == (2254, 4)
    np.testing.assert_allclose(anchors[:2], [[0.5 / 28, 0.5 / 28, 1, 1]] * 2)
    np.testing.assert_allclose(anchors[28 * 28 * 2, :2], [0.5 / 14, 0.5 / 14])
    block = anchors[28 * 28 * 2 + 14 * 14 * 2:]
    assert len(block) == 7 * 7 * 6 and np.allclose(block[:6, :2], 0.5 / 7)
    np.testing.assert_allclose(anchors[-1, :2], [6.5 / 7, 6.5 / 7])


def test_anchor_sizes_follow_scales_and_aspect_ratios():
    spec = parse_model_spec(dict(RAW_SPEC, anchors={
        "num_layers": 2, "strides": [8, 16], "aspect_ratios": [1.0, 2.0], "min_scale": 0.2, "max_scale": 0.8}))
    anchors = generate_anchors(spec.anchors, (32, 32))
    assert len(anchors) == 4 * 4 * 3 + 2 * 2 * 3
    r2 = np.sqrt(2.0)
    np.testing.assert_allclose(anchors[:3, 2:], [[0.2, 0.2], [0.2 * r2, 0.2 / r2], [0.4, 0.4]])
    np.testing.assert_allclose(anchors[48:51, 2:], [[0.8, 0.8], [0.8 * r2, 0.8 / r2], [np.sqrt(0.8)] * 2])


@pytest.fixture(scope="module")
def blazepose_detector():
    directory = media.models_dir()
    spec = load_model_spec(directory + "/pose_detection.spec.yaml")
    model = open_model(ModelFiles(directory + "/pose_detection.tflite"), "cpu")
    return Detector(model, spec, score_threshold=0.5, nms_iou=0.3)


def test_real_detector_finds_the_astronaut(blazepose_detector):
    import cv2

    image = cv2.imread(media.media("astronaut.png"))
    found = blazepose_detector.detect(image)
    assert len(found.scores) >= 1 and found.scores[0] >= 0.5
    x0, y0, x1, y1 = found.boxes[0]
    face = (225, 130)  # hand-labelled: the astronaut's face in the 512 x 512 photo
    assert x0 < face[0] < x1 and y0 < face[1] < y1
    assert y1 - y0 > 0.8 * image.shape[0]  # a half-body portrait: the body box is taller than the photo


# Hand-labelled torso centres of the near pedestrians in Debian opencv-doc's vtest.avi (768 x 576).
VTEST_PERSONS = {540: (262, 440), 550: (198, 435)}


@pytest.mark.parametrize("frame_index", sorted(VTEST_PERSONS))
def test_real_detector_finds_pedestrians_in_vtest(blazepose_detector, frame_index):
    frame = media.video_frame(media.media("vtest.avi"), frame_index)
    found = blazepose_detector.detect(frame)
    px, py = VTEST_PERSONS[frame_index]
    inside = [(b, s) for b, s in zip(found.boxes, found.scores) if b[0] < px < b[2] and b[1] < py < b[3]]
    assert inside, "no person box around %s in frame %d: %s" % ((px, py), frame_index, found.boxes.round())
    box, score = inside[0]
    assert score >= 0.5 and 60 < box[3] - box[1] < 400  # persons there are ~130 px tall
