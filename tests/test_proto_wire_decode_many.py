"""decode_frame2d_many: the receiver's one-pass decoding of every queued Frame2D gives what decode_frame2d gives
for each, and a bad message among good ones comes back as its own WireError without touching the others."""
import numpy as np
import pytest
from edgepose.proto import edgepose_pb2 as pb
from edgepose.proto import wire
from edgepose.proto.wire_bench import reference_frame, reference_persons
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st


def frames_of_mixed_layouts():
    """Frames whose persons need different coordinate bit widths (small, 720p and 4096 px boxes), one empty;
    each with its own seq and source index (one from a camera: none)."""
    boxes = [(60.0, 90.0), (200.0, 450.0), (3000.0, 4000.0), (200.0, 450.0)]
    counts = [1, 6, 2, 0]
    out = []
    for k, (box, count) in enumerate(zip(boxes, counts)):
        size = (4096, 4096) if box[0] > 1000 else (1280, 720)
        frame = reference_frame(reference_persons(count, seed=k, box=box, size=size), size=size)
        out.append(wire.encode_frame2d(frame._replace(sensor_id="cam%d" % k, seq=k, source_index=k or None)))
    return out


def assert_same_frame(a, b):
    assert a._replace(persons=None) == b._replace(persons=None)   # every field but the arrays
    for field in wire.Persons2D._fields:
        x, y = getattr(a.persons, field), getattr(b.persons, field)
        assert x.shape == y.shape and x.dtype == y.dtype and np.array_equal(x, y)


def test_many_equals_one_by_one_across_layouts():
    payloads = frames_of_mixed_layouts()
    coord_bits = set()
    for payload in payloads:
        message = pb.Frame2D()
        message.ParseFromString(payload)
        coord_bits.add(message.persons.coord_bits)
    assert len(coord_bits) >= 3        # the batch really mixes layouts
    decoded = wire.decode_frame2d_many(payloads)
    assert len(decoded) == len(payloads)
    for got, payload in zip(decoded, payloads):
        assert_same_frame(got, wire.decode_frame2d(payload))
    assert wire.decode_frame2d_many([]) == []


def with_persons(payload, **fields):
    message = pb.Frame2D()
    message.ParseFromString(payload)
    for name, value in fields.items():
        setattr(message.persons, name, value)
    return message.SerializeToString()


@pytest.mark.parametrize("bad, field", [
    (b"\xff\x07 not protobuf", "not a valid"),
    ("text", "expected bytes"),
    (b"", "sensor_id"),
    ("short packed", "persons.packed"),
    ("coord_bits", "persons.coord_bits"),
])
def test_a_bad_message_is_dropped_alone(bad, field):
    good = frames_of_mixed_layouts()
    if bad == "short packed":
        bad = with_persons(good[1], packed=good[1][-300:-10])
    elif bad == "coord_bits":
        bad = with_persons(good[2], coord_bits=18 * 32 + 1)
    for position in range(len(good) + 1):
        batch = good[:position] + [bad] + good[position:]
        decoded = wire.decode_frame2d_many(batch)
        assert isinstance(decoded[position], wire.WireError) and field in str(decoded[position])
        with pytest.raises(wire.WireError, match=field):
            wire.decode_frame2d(bad)
        rest = decoded[:position] + decoded[position + 1:]
        for got, payload in zip(rest, good):
            assert_same_frame(got, wire.decode_frame2d(payload))


def test_absent_joints_and_stray_bytes_of_an_empty_message():
    persons = reference_persons(2, seed=5)
    conf = persons.conf.copy()
    conf[1, 3:9] = 0
    first = wire.encode_frame2d(reference_frame(persons._replace(conf=conf)))
    empty = with_persons(wire.encode_frame2d(reference_frame(wire.Persons2D.empty())), packed=b"\x5a" * 13)
    a, b, c = wire.decode_frame2d_many([first, empty, first])
    assert len(b.persons.ids) == 0 and b.persons.joints.shape == (0, 17, 2)
    assert_same_frame(a, c)
    assert np.all(a.persons.joints[1, 3:9] == 0) and np.all(a.persons.cov[1, 3:9] == 0)
    np.testing.assert_allclose(a.persons.joints[0], persons.joints[0], atol=1 / 32)


GOOD = frames_of_mixed_layouts()


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.integers(0, len(GOOD) - 1), st.lists(st.tuples(st.integers(0, 10 ** 6), st.integers(0, 255)),
                                                                   max_size=3)), min_size=1, max_size=6))
def test_mutated_batches_decode_as_one_by_one(picks):
    """Good and byte-mutated messages mixed: each result is what decode_frame2d makes of that message."""
    batch = []
    for index, edits in picks:
        data = bytearray(GOOD[index])
        for position, value in edits:
            data[position % len(data)] = value
        batch.append(bytes(data))
    decoded = wire.decode_frame2d_many(batch)
    assert len(decoded) == len(batch)   # one result per message, the bad ones included
    for got, payload in zip(decoded, batch):
        try:
            alone = wire.decode_frame2d(payload)
        except wire.WireError as error:
            assert isinstance(got, wire.WireError) and str(got) == str(error)
        else:
            assert_same_frame(got, alone)
