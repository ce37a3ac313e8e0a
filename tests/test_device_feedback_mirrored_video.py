"""The mirrored-crop swap on a real frame with the real models: on the Pose2Sim demo's cam02 (frame 50) the net
takes the person, who faces the camera with a bowed head under a blue cap, for one seen from behind. With the
person as the other views know it (the OpenPose reference of the frame, in the role of the backend's feedback)
the sensor swaps the sides back, and drops the head and hips the net placed from the wrong side (the face on the back
of the head) rather than swapping them."""
import numpy as np
import pytest
from edgepose.device import app
from edgepose.proto import wire
from edgepose.proto.calibration import fitted_pixels
from edgepose.proto.config_schema import defaults
from edgepose.proto.config_sensor import SENSOR_SCHEMA
from edgepose.proto.joints import FLIP, JOINT_INDEX
from helpers_devapp import models_config
from helpers_track2d import openpose_reference, pose2sim_camera, read_frames

FRAME = 50
FACE = [JOINT_INDEX[name] for name in ("nose", "left_eye", "right_eye")]
BY_FACING = FACE + [JOINT_INDEX[name] for name in ("left_ear", "right_ear", "left_hip", "right_hip")]
LATERAL = [j for j in range(len(FLIP)) if FLIP[j] != j]
LIMBS = [j for j in LATERAL if j not in BY_FACING]
REFERENCE_SIZE = (1088, 1920)  # the images OpenPose ran on; cam02's video is a 1080-wide re-encode


@pytest.fixture(scope="module")
def scene():
    video, folder = pose2sim_camera("cam02")
    image = read_frames(video, FRAME, 1)[0]
    people = openpose_reference(folder, FRAME + 1)[FRAME]
    person = people[np.argmax((people[..., 2] > 0.3).sum(axis=1))]
    size = (image.shape[1], image.shape[0])
    return image, np.concatenate([fitted_pixels(person[:, :2], REFERENCE_SIZE, size), person[:, 2:]], axis=1)


def _sensor(feedback: bool):
    config = defaults(SENSOR_SCHEMA)
    config["models"] = models_config()
    config["feedback"]["enabled"] = feedback
    return app.pipeline_factory(config)(*app.model_stages(config["models"], "cpu")())


def _main_person(frame: wire.Frame2D, reference: np.ndarray):
    """The sent person nearest the reference (by the median distance over its present joints, either side)."""
    persons = frame.persons
    assert len(persons.ids) > 0, "the sensor sent no person"
    distance = np.linalg.norm(persons.joints - reference[None, :, :2], axis=-1)
    mirrored = np.linalg.norm(persons.joints[:, list(FLIP)] - reference[None, :, :2], axis=-1)
    score = [np.median(np.minimum(d, m)[c > 0]) for d, m, c in zip(distance, mirrored, persons.conf)]
    best = int(np.argmin(score))
    return persons.joints[best], persons.conf[best]


def test_a_crop_the_net_saw_mirrored_gets_its_sides_swapped_and_its_head_and_hips_dropped(scene):
    image, reference = scene
    seen = reference[:, 2] > 0.3
    alone, alone_conf = _main_person(_sensor(False).process(image, 0)[0], reference)
    error = np.linalg.norm(alone - reference[:, :2], axis=-1)
    mirror_error = np.linalg.norm(alone[list(FLIP)] - reference[:, :2], axis=-1)
    limbs = [j for j in LIMBS if seen[j] and alone_conf[j] > 0]
    assert len(limbs) >= 8
    assert mirror_error[limbs].sum() < 0.5 * error[limbs].sum()   # the net saw the person mirrored

    persons = wire.Persons2D(np.zeros((1, 4)), np.ones(1), np.zeros(1, dtype=np.int64), reference[None, :, :2],
                             np.where(seen, np.minimum(reference[:, 2] + 0.3, 1.0), 0.0)[None],
                             np.tile([225.0, 0.0, 225.0], (1, len(FLIP), 1)))
    feedback = wire.Feedback2D("cam02", 0, 0, 0, persons)
    frame, use = _sensor(True).process(image, 0, feedback)
    assert use.outcome == "used"
    joints, conf = _main_person(frame, reference)
    swapped_error = np.linalg.norm(joints - reference[:, :2], axis=-1)
    assert np.median(swapped_error[limbs]) < 0.5 * np.median(error[limbs])      # the sides as the views know them
    assert np.all(conf[BY_FACING] == 0)                                          # head and hips dropped ...
    face = [j for j in FACE if seen[j] and alone_conf[j] > 0]
    assert face and np.mean(error[face]) > 2 * np.median(swapped_error[limbs])  # ... where the net had the face
    assert np.all(conf[LIMBS] > 0)
