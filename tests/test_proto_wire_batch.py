"""encode_feedback2d_many: the backend's one-pass encoding of every sensor's feedback gives the same bytes as
encoding each alone, and fails like it."""
import numpy as np
import pytest
from edgepose.proto.wire import Feedback2D, Persons2D, WireError, decode_feedback2d, encode_feedback2d, encode_feedback2d_many


def random_persons(rng, count):
    """Persons with some absent joints, correlated covariances and boxes around their joints."""
    joints = rng.uniform(0, 1200, (count, 1, 2)) + rng.uniform(0, 300, (count, 17, 2))
    conf = rng.uniform(0.05, 1.0, (count, 17)) * (rng.uniform(size=(count, 17)) > 0.2)
    sx, sy = rng.uniform(0.5, 20, (2, count, 17))
    rho = rng.uniform(-0.9, 0.9, (count, 17))
    cov = np.stack([sx * sx, rho * sx * sy, sy * sy], axis=-1) * (conf[..., None] > 0)
    joints = joints * (conf[..., None] > 0)
    boxes = np.concatenate([joints.min(axis=1), joints.max(axis=1)], axis=1)
    return Persons2D(boxes, rng.uniform(size=count), np.arange(count), joints, conf, cov)


def feedbacks(cameras, persons, seed=0):
    rng = np.random.RandomState(seed)
    return [Feedback2D("cam%d" % c, 10 ** 18 + 99, 10 ** 18 + 7, 33000000, random_persons(rng, persons))
            for c in range(cameras)]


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
