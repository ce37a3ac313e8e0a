"""encode_feedback2d_many: the backend's one-pass encoding of every sensor's feedback gives the same bytes as
encoding each alone, and fails like it."""
import numpy as np
import pytest
from edgepose.backend.synthetic import frame_set, ring_rig, walking_persons
from edgepose.proto.wire import Feedback2D, Persons2D, WireError, decode_feedback2d, encode_feedback2d, encode_feedback2d_many


def feedbacks(cameras, persons, seed=0):
    rig = ring_rig(cameras)
    truth = walking_persons(persons, 1, area_m=6.0)[0]
    frames = frame_set(rig, truth, 10 ** 18, 0, noise_px=3.0, rng=np.random.RandomState(seed))
    return [Feedback2D(name, 10 ** 18 + 99, 10 ** 18 + 7, 33_000_000, f.persons) for name, f in frames.items()]


@pytest.mark.parametrize("cameras, persons", [(4, 1), (16, 6), (8, 12)])
def test_many_equals_one_by_one(cameras, persons):
    batch = feedbacks(cameras, persons)
    batch[1] = batch[1]._replace(persons=Persons2D.empty())
    encoded = encode_feedback2d_many(batch)
    assert encoded == [encode_feedback2d(f) for f in batch]
    back = decode_feedback2d(encoded[0])
    np.testing.assert_allclose(back.persons.joints, batch[0].persons.joints, atol=1 / 32)
    assert encode_feedback2d_many([]) == []


def test_a_bad_member_fails_the_batch_with_the_field_named():
    batch = feedbacks(4, 2)
    joints = batch[2].persons.joints.copy()
    joints[0, 0] = np.nan
    batch[2] = batch[2]._replace(persons=batch[2].persons._replace(joints=joints))
    with pytest.raises(WireError, match="Feedback2D.persons.joints"):
        encode_feedback2d_many(batch)
    with pytest.raises(WireError, match="Feedback2D.target_ns"):
        encode_feedback2d_many([batch[0]._replace(target_ns=0)])
