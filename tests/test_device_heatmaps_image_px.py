"""postprocess's one product to image px against the step-by-step mapping (crops.apply_affine, transform_covariance)."""
import numpy as np
import pytest
from edgepose.device import crops as C
from edgepose.device import heatmaps as H
from helpers_device import gaussian_map, rotated_cov

HW = (64, 48)


def _heatmaps(num_crops, rng):
    maps = [[gaussian_map(HW, rng.uniform([3, 3], [45, 61]), rotated_cov(*rng.uniform([1.5, 1.0, -3], [4, 2, 3])),
                          rng.uniform(0.4, 1.0)) for _ in range(17)] for _ in range(num_crops)]
    return np.asarray(maps, dtype=np.float32)


@pytest.mark.parametrize("num_crops", [1, 3])
def test_postprocess_maps_joints_and_covariances_like_apply_affine_and_transform_covariance(num_crops):
    rng = np.random.RandomState(num_crops)
    heatmaps = _heatmaps(num_crops, rng)
    # General affines (rotation and shear, not only a crop's scale and shift) exercise every map entry.
    image_from_heatmap = rng.normal(0.0, 3.0, (num_crops, 2, 3))
    out = H.postprocess(heatmaps, image_from_heatmap, cov_scale=0.7)
    index, refined, value = H.peaks(heatmaps)
    cov = H.covariances(heatmaps, index, refined, value)
    np.testing.assert_allclose(out.joints, C.apply_affine(image_from_heatmap, refined), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(out.cov, 0.7 * C.transform_covariance(image_from_heatmap, cov), rtol=1e-9,
                               atol=1e-9)


def test_postprocess_needs_one_affine_per_crop():
    heatmaps = _heatmaps(2, np.random.RandomState(0))
    affine = C.invert_affine(C.crop_affine(np.array([[0.0, 0.0, 120.0, 160.0]]), (HW[1], HW[0])))
    with pytest.raises(ValueError, match="image_from_heatmap"):
        H.postprocess(heatmaps, affine)
    with pytest.raises(ValueError, match="image_from_heatmap"):
        H.postprocess(heatmaps, np.zeros((2, 3, 3)))
