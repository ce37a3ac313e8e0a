"""The crop tracker on real video with the real models: across a 3 s gap between detector runs it follows
the person about as well as the detector run on every frame (which is what the period saves)."""
import numpy as np
import pytest
from edgepose.device import app
from edgepose.device.boxes import iou
from helpers_devapp import MEDIA_DIR, VTEST_FIRST_FRAME, models_config
from helpers_track2d import EVERY_FRAME_S, errors_against, openpose_reference, pose2sim_camera, read_frames, run_pipeline

GAP_S = 3.0


@pytest.fixture(scope="module")
def stages():
    return app.model_stages(models_config(), "cpu")()


def test_across_a_3s_gap_the_2d_error_against_openpose_is_within_15_percent_of_detecting_every_frame(stages):
    video, folder = pose2sim_camera("cam01")
    frames = read_frames(video)  # 100 frames at 60 fps: one detection, then tracking only
    reference = openpose_reference(folder, len(frames))
    every = run_pipeline(frames, 60.0, EVERY_FRAME_S, stages=stages)
    gap = run_pipeline(frames, 60.0, GAP_S, stages=stages)
    every_error, gap_error = errors_against(every, reference), errors_against(gap, reference)
    print("detector every frame", every_error, "\nperiod 3 s", gap_error, sum(gap.detected), "detections")
    assert sum(gap.detected) <= 10  # re-detections of degenerate crops only
    assert gap_error["median_px"] <= 1.15 * every_error["median_px"]
    assert gap_error["coverage"] >= every_error["coverage"] - 0.05


def test_a_pedestrian_keeps_one_track_and_the_joints_the_detector_would_give_across_a_3s_gap(stages):
    path = MEDIA_DIR + "/vtest.avi"
    frames = read_frames(path, VTEST_FIRST_FRAME, 60)  # 6 s at 10 fps: pedestrians walking through
    if len(frames) < 60:
        pytest.skip(f"test media {path} not downloaded: run `tools/fetch-test-media.sh`")
    every = run_pipeline(frames, 10.0, EVERY_FRAME_S, stages=stages)
    gap = run_pipeline(frames, 10.0, GAP_S, stages=stages)
    assert sum(gap.detected) <= 15  # of 60: the period twice, the rest re-detections of degenerate crops
    seen = [p for p in gap.persons if len(p.ids)]
    assert len(seen) >= sum(len(p.ids) > 0 for p in every.persons) - 3
    ids = np.concatenate([p.ids for p in seen])
    assert np.bincount(ids).max() >= 0.8 * len(seen)  # one track id for the walk
    relative = []
    for a, b in zip(every.persons, gap.persons):
        if len(a.ids) and len(b.ids):
            overlap = iou(b.boxes, a.boxes)
            i, j = np.unravel_index(overlap.argmax(), overlap.shape)
            both = (a.conf[j] > 0) & (b.conf[i] > 0)
            if overlap[i, j] > 0.3 and both.any():
                distance = np.linalg.norm(a.joints[j] - b.joints[i], axis=1)[both]
                relative.append(np.median(distance) / (b.boxes[i, 3] - b.boxes[i, 1]))
    assert len(relative) >= 30 and np.median(relative) < 0.05
