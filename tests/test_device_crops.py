"""Crop geometry: crop boxes, affine maps (OpenCV pixel centres), matching, preprocess."""
import numpy as np
import pytest
from edgepose.device import crops as C


def test_crop_boxes_pad_to_aspect_then_scale_about_the_centre():
    boxes = np.array([[100.0, 50.0, 200.0, 450.0], [10.0, 10.0, 410.0, 110.0]])
    out = C.crop_boxes(boxes, aspect=0.75, scale=1.25)
    w, h = out[:, 2] - out[:, 0], out[:, 3] - out[:, 1]
    np.testing.assert_allclose(w / h, 0.75)
    np.testing.assert_allclose(0.5 * (out[:, :2] + out[:, 2:]), 0.5 * (boxes[:, :2] + boxes[:, 2:]))
    # Tall box: height kept, then x1.25; wide box: width kept, then x1.25.
    np.testing.assert_allclose([h[0], w[1]], [400 * 1.25, 400 * 1.25])
    assert np.all(out[:, :2] <= boxes[:, :2]) and np.all(out[:, 2:] >= boxes[:, 2:])


def test_crop_affine_maps_crop_edges_onto_outer_pixel_edges_and_heatmap_onto_input():
    crop = np.array([[40.0, 20.0, 232.0, 276.0]])
    to_input = C.crop_affine(crop, (192, 256))
    to_heatmap = C.crop_affine(crop, (48, 64))
    corners = np.array([[[40.0, 20.0], [232.0, 276.0]]])
    np.testing.assert_allclose(C.apply_affine(to_input, corners), [[[-0.5, -0.5], [191.5, 255.5]]])
    np.testing.assert_allclose(C.apply_affine(to_heatmap, corners), [[[-0.5, -0.5], [47.5, 63.5]]])
    # Heatmap pixel k sits at the centre of input pixels 4k .. 4k + 3, i.e. at input 4k + 1.5.
    k = np.array([[[0.0, 0.0], [10.0, 20.0], [47.0, 63.0]]])
    through_image = C.apply_affine(to_input, C.apply_affine(C.invert_affine(to_heatmap), k))
    np.testing.assert_allclose(through_image, 4 * k + 1.5)


def test_crop_affine_rejects_degenerate_crops():
    with pytest.raises(ValueError, match="positive width"):
        C.crop_affine(np.array([[5.0, 5.0, 5.0, 9.0]]), (48, 64))


def test_invert_and_apply_affine_round_trip_for_general_maps():
    rng = np.random.RandomState(0)
    affine = rng.normal(size=(3, 2, 3))
    points = rng.normal(size=(3, 17, 2)) * 100
    back = C.apply_affine(C.invert_affine(affine), C.apply_affine(affine, points))
    np.testing.assert_allclose(back, points, atol=1e-9)
    manual = np.einsum("nij,nkj->nki", affine[:, :, :2], points) + affine[:, None, :, 2]
    np.testing.assert_allclose(C.apply_affine(affine, points), manual)


def test_transform_covariance_is_a_c_at():
    rng = np.random.RandomState(1)
    affine = rng.normal(size=(2, 2, 3))
    root = rng.normal(size=(2, 5, 2, 2))
    full = root @ root.transpose(0, 1, 3, 2)
    cov = np.stack([full[..., 0, 0], full[..., 0, 1], full[..., 1, 1]], axis=-1)
    linear = affine[:, None, :, :2]
    expected = linear @ full @ linear.transpose(0, 1, 3, 2)
    out = C.transform_covariance(affine, cov)
    np.testing.assert_allclose(
        out, np.stack([expected[..., 0, 0], expected[..., 0, 1], expected[..., 1, 1]], -1))


def test_keypoint_boxes_use_confident_joints_only():
    joints = np.array([[[10.0, 20.0], [30.0, 5.0], [500.0, 500.0]], [[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]])
    conf = np.array([[0.9, 0.5, 0.1], [0.0, 0.2, 0.3]])
    boxes = C.keypoint_boxes(joints, conf, threshold=0.3)
    np.testing.assert_allclose(boxes[0], [10.0, 5.0, 30.0, 20.0])
    assert np.isnan(boxes[1]).all()


def test_match_boxes_is_globally_optimal_and_rejects_low_iou():
    a = np.array([[0.0, 0.0, 10.0, 1.0], [2.5, 0.0, 12.5, 1.0], [100.0, 0.0, 110.0, 1.0]])
    b = np.array([[1.0, 0.0, 11.0, 1.0], [-1.5, 0.0, 8.5, 1.0], [106.0, 0.0, 116.0, 1.0]])
    # IoU a0-b0 0.82 is the best pair, but taking it leaves a1-b1 at 0.43; the optimum is a0-b1 + a1-b0
    # (0.74 each). a2-b2 overlap 4 / 16 = 0.25 is below the minimum.
    ia, ib = C.match_boxes(a, b, min_iou=0.5)
    assert sorted(zip(ia.tolist(), ib.tolist())) == [(0, 1), (1, 0)]
    ia, ib = C.match_boxes(a, b, min_iou=0.2)
    assert (2, 2) in set(zip(ia.tolist(), ib.tolist()))
    assert C.match_boxes(a, np.zeros((0, 4)), 0.4)[0].size == 0


@pytest.mark.parametrize("seed", range(5))
def test_match_boxes_with_one_box_on_a_side_picks_as_the_solver(seed):
    """One box against several is answered without the solver; its pick (first of equal IoUs too) and the
    IoU minimum must agree with linear_sum_assignment's."""
    from scipy.optimize import linear_sum_assignment

    rng = np.random.RandomState(seed)
    many = np.round(rng.uniform(0, 20, (6, 2)), 0)
    many = np.concatenate([many, many + 10.0], axis=1)
    many[3] = many[1]  # equal IoUs: the first wins
    one = many[1:2] + rng.uniform(-2, 2)
    for a, b in ((one, many), (many, one), (one, one + 30.0)):
        overlap = C.iou(a, b)
        for min_iou in (0.0, 0.3, 0.9):
            ia, ib = linear_sum_assignment(1.0 - overlap)
            good = overlap[ia, ib] >= min_iou
            got = C.match_boxes(a, b, min_iou)
            assert [x.tolist() for x in got] == [ia[good].tolist(), ib[good].tolist()]
            assert all(x.dtype == np.int64 for x in got)


def _gradient_image():
    """640x480 BGR image whose channels encode x, y and a constant, so a warp can be checked per pixel."""
    ys, xs = np.mgrid[0:480, 0:640]
    return np.stack([xs * 255 // 639, ys * 255 // 479, np.full_like(xs, 77)], axis=-1).astype(np.uint8)


def test_preprocess_warps_the_crop_onto_the_input_through_its_affine():
    image = _gradient_image()
    crop = C.crop_boxes(np.array([[200.0, 100.0, 330.0, 380.0]]))[0]
    tensor, affine = C.preprocess(image, crop, (256, 192), rgb=False)
    assert tensor.shape == (1, 256, 192, 3) and tensor.dtype == np.float32
    np.testing.assert_allclose(affine, C.crop_affine(crop[None], (192, 256))[0])
    # Each input pixel shows the image at the inverse-mapped position (bilinear, so within one level).
    v, u = np.mgrid[0:256:17, 0:192:13]
    source = C.apply_affine(C.invert_affine(affine[None]), np.stack([u, v], -1).reshape(1, -1, 2))[0]
    expected = np.stack([source[:, 0] * 255 / 639, source[:, 1] * 255 / 479], -1) / 255.0
    got = tensor[0, v.ravel(), u.ravel(), :2]
    np.testing.assert_allclose(got, expected, atol=1.5 / 255)
    np.testing.assert_allclose(tensor[0, ..., 2], 77 / 255.0, atol=1e-6)


def test_preprocess_fills_outside_the_image_with_black():
    image = _gradient_image()
    tensor, _ = C.preprocess(image, np.array([-200.0, -200.0, -8.0, 56.0]), (256, 192))
    assert np.all(tensor == 0.0)


@pytest.mark.parametrize("quant, first, last", [
    (None, 0.0, 1.0),
    (C.Quantisation(1.0 / 255, 0, np.uint8), 0, 255),
    (C.Quantisation(1.0 / 255, -128, np.int8), -128, 127),
    (C.Quantisation(2.0 / 255, 0, np.int8), 0, 127),
])
def test_preprocess_quantises_from_scale_and_zero_point(quant, first, last):
    row = np.arange(256, dtype=np.uint8)
    image = np.repeat(np.repeat(row[None, :, None], 4, axis=0), 3, axis=2)
    tensor, _ = C.preprocess(image, np.array([-0.5, -0.5, 255.5, 3.5]), (4, 256), quant=quant)
    expected_dtype = np.float32 if quant is None else quant.dtype
    assert tensor.dtype == expected_dtype
    values = tensor[0, 1, :, 0].astype(np.float64)
    assert values[0] == first and values[-1] == last
    if quant is not None:
        real = quant.scale * (values - quant.zero_point)
        inside = (values > np.iinfo(quant.dtype).min) & (values < np.iinfo(quant.dtype).max)
        expected = (np.arange(256) / 255.0)[inside]
        np.testing.assert_allclose(real[inside], expected, atol=quant.scale / 2 + 1e-9)


def test_preprocess_swaps_bgr_to_rgb_and_validates_the_image():
    image = np.zeros((8, 8, 3), dtype=np.uint8)
    image[..., 0] = 255  # blue in BGR
    tensor, _ = C.preprocess(image, np.array([-0.5, -0.5, 7.5, 7.5]), (8, 8))
    assert np.all(tensor[0, ..., 2] == 1.0) and np.all(tensor[0, ..., 0] == 0.0)
    with pytest.raises(ValueError, match="HxWx3 uint8"):
        C.preprocess(image.astype(np.float32), np.array([0.0, 0.0, 4.0, 4.0]), (8, 8))
