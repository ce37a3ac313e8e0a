"""Round trips, precision and malformed input for the wire codec."""
import numpy as np
import pytest
from edgepose.proto import edgepose_pb2 as pb
from edgepose.proto import wire
from edgepose.proto.wire_bench import reference_frame, reference_persons
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st


def cov_matrices(cov):
    return np.stack([cov[..., [0, 1]], cov[..., [1, 2]]], axis=-2)


def assert_persons_close(decoded, original):
    present = original.conf >= 1 / 510
    assert np.array_equal(decoded.ids, original.ids)
    np.testing.assert_allclose(decoded.conf, np.round(original.conf * 255) / 255, atol=1e-12)
    assert np.all(np.abs(decoded.joints - original.joints)[present] <= 1 / 32 + 1e-9)
    assert np.all(np.abs(decoded.scores - original.scores) <= 1 / 510 + 1e-12)
    truth = cov_matrices(original.cov)[present]
    error = np.linalg.norm(cov_matrices(decoded.cov)[present] - truth, axis=(-2, -1))
    assert np.all(error <= 1e-3 * np.linalg.norm(truth, axis=(-2, -1)) + 1e-12)
    assert np.all(decoded.conf[~present] == 0) and np.all(decoded.cov[~present] == 0)


@pytest.mark.parametrize("count", [0, 1, 6, wire.MAX_PERSONS])
def test_frame2d_round_trip(count):
    persons = reference_persons(count, seed=count)
    frame = reference_frame(persons)
    decoded = wire.decode_frame2d(wire.encode_frame2d(frame))
    assert decoded.sensor_id == frame.sensor_id and decoded.seq == frame.seq
    assert decoded.capture_ns == frame.capture_ns
    assert abs(decoded.send_ns - frame.send_ns) < 10_000
    assert (decoded.width, decoded.height, decoded.config_version, decoded.model_set_id) == (1280, 720, 7, 0x5EED1234)
    assert decoded.feedback_age_ns == frame.feedback_age_ns
    for stage in wire.STAGES:
        assert decoded.stage_ms[stage] == pytest.approx(frame.stage_ms[stage], abs=0.005)
    assert_persons_close(decoded.persons, persons)


def test_missing_joints_and_no_feedback_round_trip():
    persons = reference_persons(3, seed=4)
    conf = persons.conf.copy()
    conf[0, :5] = 0
    conf[2] = 0
    joints = persons.joints.copy()
    joints[0, :5] = np.nan   # absent joints may hold anything
    persons = persons._replace(conf=conf, joints=joints)
    frame = reference_frame(persons)._replace(feedback_age_ns=None)
    decoded = wire.decode_frame2d(wire.encode_frame2d(frame))
    assert decoded.feedback_age_ns is None
    assert_persons_close(decoded.persons, persons)


def test_coordinates_keep_precision_up_to_4096_px():
    persons = reference_persons(2, seed=1, box=(4000.0, 4000.0), size=(4096, 4096))
    frame = reference_frame(persons, size=(4096, 4096))
    assert_persons_close(wire.decode_frame2d(wire.encode_frame2d(frame)).persons, persons)


def test_joint_outside_its_box_grows_the_box():
    persons = reference_persons(1, seed=2)
    joints = persons.joints.copy()
    joints[0, 3] = persons.boxes[0, :2] - 37.3
    persons = persons._replace(joints=joints)
    decoded = wire.decode_frame2d(wire.encode_frame2d(reference_frame(persons))).persons
    assert_persons_close(decoded, persons)
    assert np.all(decoded.boxes[0, :2] <= joints[0, 3] + 1e-9)


def test_reference_frame_meets_the_size_goal():
    assert len(wire.encode_frame2d(reference_frame(reference_persons(1)))) <= 220


def test_feedback_and_skeletons_round_trip():
    persons = reference_persons(4, seed=3)
    feedback = wire.Feedback2D("cam7", 2_000_000_000_000_000_000, 1_999_999_999_900_000_000, 100_000_000, persons)
    decoded = wire.decode_feedback2d(wire.encode_feedback2d(feedback))
    assert (decoded.sensor_id, decoded.target_ns, decoded.send_ns, decoded.delay_ns) == feedback[:4]
    assert_persons_close(decoded.persons, persons)

    rng = np.random.RandomState(0)
    skeletons = wire.Skeletons3D(5, {"cam1": 3, "cam2": 4}, np.array([4, 9]), rng.normal(size=(2, 17, 3)),
                                 rng.uniform(0, 1e-3, (2, 17, 6)), rng.uniform(0, 1, (2, 17)))
    back = wire.decode_skeletons3d(wire.encode_skeletons3d(skeletons))
    assert back.time_ns == 5 and back.capture_ns == {"cam1": 3, "cam2": 4} and list(back.ids) == [4, 9]
    for field in ("joints", "cov", "conf"):
        np.testing.assert_allclose(getattr(back, field), getattr(skeletons, field), rtol=1e-6, atol=1e-7)


def test_encoder_refuses_what_the_wire_cannot_carry():
    persons = reference_persons(1)
    with pytest.raises(wire.WireError, match="persons.joints: not finite"):
        joints = persons.joints.copy()
        joints[0, 0, 0] = np.inf
        wire.encode_frame2d(reference_frame(persons._replace(joints=joints)))
    with pytest.raises(wire.WireError, match="persons.cov: shape"):
        wire.encode_frame2d(reference_frame(persons._replace(cov=persons.cov[..., :2])))
    with pytest.raises(wire.WireError, match="sensor_id"):
        wire.encode_frame2d(reference_frame(persons)._replace(sensor_id=""))
    with pytest.raises(wire.WireError, match="stage_ms"):
        wire.encode_frame2d(reference_frame(persons)._replace(stage_ms={"warp": 1.0}))


def corrupt(message_type, **fields):
    base = {pb.Frame2D: wire.encode_frame2d(reference_frame(reference_persons(2)))}[message_type]
    message = message_type()
    message.ParseFromString(base)
    for name, value in fields.items():
        target = message
        *path, last = name.split("__")
        for part in path:
            target = getattr(target, part)
        if isinstance(value, list):
            del getattr(target, last)[:]
            getattr(target, last).extend(value)
        else:
            setattr(target, last, value)
    return message.SerializeToString()


@pytest.mark.parametrize("fields, field_named", [
    ({"sensor_id": ""}, "sensor_id"),
    ({"sensor_id": "x" * 65}, "sensor_id"),
    ({"capture_ns": 0}, "capture_ns"),
    ({"width": 0}, "width"),
    ({"height": 100000}, "height"),
    ({"stage_10us": [1] * 9}, "stage_10us"),
    ({"persons__coord_bits": 0}, "coord_bits"),
    ({"persons__coord_bits": 18 * 32 + 3}, "coord_bits"),
    ({"persons__packed": b"\0" * 3}, "packed"),
    ({"persons__ids": list(range(65))}, "persons.ids"),
    ({"persons__ids": [1, 2, 3]}, "packed"),
])
def test_malformed_fields_are_named(fields, field_named):
    with pytest.raises(wire.WireError, match=field_named):
        wire.decode_frame2d(corrupt(pb.Frame2D, **fields))


def test_truncated_and_foreign_bytes_raise_wire_error():
    data = wire.encode_frame2d(reference_frame(reference_persons(2)))
    # Cuts inside the persons field (the last one) cannot parse; a cut at a field boundary before it is a
    # well-formed frame without persons, which protobuf cannot tell apart (ZeroMQ delivers whole messages).
    for cut in range(len(data) - 300, len(data)):
        with pytest.raises(wire.WireError):
            wire.decode_frame2d(data[:cut])
    with pytest.raises(wire.WireError, match="sensor_id"):
        wire.decode_frame2d(b"")
    with pytest.raises(wire.WireError, match="expected bytes"):
        wire.decode_frame2d("text")
    # A length field claiming 2 GB must fail fast, not allocate.
    with pytest.raises(wire.WireError):
        wire.decode_frame2d(b"\x5a\xff\xff\xff\xff\x07" + b"\0" * 10)


def test_skeletons_with_wrong_array_sizes_are_refused():
    message = pb.Skeletons3D(time_ns=1, ids=[1], joints=b"\0" * 8, cov=b"", conf=b"")
    with pytest.raises(wire.WireError, match="Skeletons3D.joints"):
        wire.decode_skeletons3d(message.SerializeToString())
    nan = np.full((1, 17, 3), np.nan, dtype="<f4").tobytes()
    message = pb.Skeletons3D(time_ns=1, ids=[1], joints=nan, cov=b"\0" * 17 * 6 * 4, conf=b"\0" * 17 * 4)
    with pytest.raises(wire.WireError, match="not finite"):
        wire.decode_skeletons3d(message.SerializeToString())


DECODERS = (wire.decode_frame2d, wire.decode_feedback2d, wire.decode_skeletons3d)


@settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=400), st.sampled_from(DECODERS))
def test_random_bytes_raise_only_wire_error(data, decode):
    try:
        decode(data)
    except wire.WireError:
        pass


VALID = wire.encode_frame2d(reference_frame(reference_persons(2)))


@settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.integers(0, len(VALID) - 1), st.integers(0, 255)), min_size=1, max_size=6),
       st.sampled_from(DECODERS))
def test_mutated_messages_raise_only_wire_error(edits, decode):
    data = bytearray(VALID)
    for position, value in edits:
        data[position] = value
    try:
        decoded = decode(bytes(data))
    except wire.WireError:
        return
    if isinstance(decoded, wire.Frame2D):
        assert np.all(np.isfinite(decoded.persons.joints)) and np.all(decoded.persons.cov[..., [0, 2]] >= 0)
