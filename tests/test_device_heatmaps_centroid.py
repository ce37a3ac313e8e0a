"""Sub-cell joint positions (`heatmap.centroid_px`): the weighted mean of the window about the peak against the
quarter-pixel step, on Gaussian blobs at random sub-pixel places and on the real pose net's heatmaps of real
frames (the Pose2Sim demo's cam04 against its OpenPose reference)."""
import numpy as np
import pytest
from edgepose.device import app
from edgepose.device import heatmaps as H
from edgepose.proto.config_schema import defaults
from edgepose.proto.config_sensor import SENSOR_SCHEMA
from helpers_devapp import models_config
from helpers_device import gaussian_map, rotated_cov
from helpers_track2d import errors_against, openpose_reference, pose2sim_camera, read_frames, run_pipeline

HW = (64, 48)
IDENTITY = np.array([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])


def _blobs(rng, count):
    centres = rng.uniform(8, 40, (count, 2))
    maps = [gaussian_map(HW, c, rotated_cov(rng.uniform(1.2, 2.5), rng.uniform(1.0, 1.5), rng.uniform(0, np.pi)),
                         rng.uniform(0.5, 1.0)) for c in centres]
    return np.stack(maps)[None].astype(np.float32), centres


def test_the_window_centroid_places_a_blob_closer_than_the_quarter_pixel_step():
    maps, centres = _blobs(np.random.RandomState(0), 17)
    stepped = H.postprocess(maps, IDENTITY, valid_threshold=0.1).joints[0]
    centred = H.postprocess(maps, IDENTITY, valid_threshold=0.1, centroid_px=2).joints[0]
    step_error = np.linalg.norm(stepped - centres, axis=-1)
    centroid_error = np.linalg.norm(centred - centres, axis=-1)
    assert centroid_error.mean() < 0.75 * step_error.mean()   # (the window's truncation pulls a wide blob's a
    assert np.median(centroid_error) < np.median(step_error)  # little toward the peak pixel)


def test_a_flat_window_keeps_the_stepped_peak_and_a_border_peak_stays_on_the_map():
    maps = np.zeros((1, 2) + HW, dtype=np.float32)
    maps[0, 0] = 0.5                                                   # flat: no weight about the peak
    maps[0, 1] = gaussian_map(HW, (0.3, 40.0), np.eye(2) * 2.0)        # at the left border
    plain = H.postprocess(maps, IDENTITY, valid_threshold=0.1)
    centred = H.postprocess(maps, IDENTITY, valid_threshold=0.1, centroid_px=2)
    np.testing.assert_array_equal(centred.joints[0, 0], plain.joints[0, 0])
    assert 0.0 <= centred.joints[0, 1, 0] < 1.5 and abs(centred.joints[0, 1, 1] - 40.0) < 0.2
    np.testing.assert_array_equal(centred.cov, plain.cov)              # the covariance is about the stepped peak


@pytest.fixture(scope="module")
def stages():
    return app.model_stages(models_config(), "cpu")()


def test_on_real_frames_the_centroid_is_nearer_the_reference_than_the_step(stages):
    video, folder = pose2sim_camera("cam04")
    frames = read_frames(video, 0, 60)
    reference = openpose_reference(folder, len(frames))
    default = defaults(SENSOR_SCHEMA)["heatmap"]["centroid_px"]
    assert default > 0
    errors = {px: errors_against(run_pipeline(frames, 60.0, 1.0, stages=stages, heatmap={"centroid_px": px}), reference)
              for px in (0, default)}
    print(errors)
    assert errors[default]["mean_px"] < errors[0]["mean_px"]
    assert errors[default]["median_px"] < errors[0]["median_px"]
    assert errors[default]["coverage"] == errors[0]["coverage"]

