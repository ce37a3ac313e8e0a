"""Frame2D.source_index: the frame's number in a recorded source, on the wire and back."""
import numpy as np
import pytest
from edgepose.proto import edgepose_pb2 as pb
from edgepose.proto import wire
from edgepose.proto.wire_bench import reference_frame, reference_persons


@pytest.mark.parametrize("index", [0, 1, 59, 123456789, 2 ** 63 - 1, np.int64(7)])
def test_source_index_round_trip(index):
    frame = reference_frame(reference_persons(1))._replace(source_index=index)
    decoded = wire.decode_frame2d(wire.encode_frame2d(frame))
    assert decoded.source_index == int(index) and type(decoded.source_index) is int
    assert decoded.capture_ns == frame.capture_ns


def test_absent_source_index_stays_absent_and_costs_nothing():
    frame = reference_frame(reference_persons(1))
    assert frame.source_index is None
    payload = wire.encode_frame2d(frame)
    assert wire.decode_frame2d(payload).source_index is None
    message = pb.Frame2D()
    message.ParseFromString(payload)
    assert not message.HasField("source_index")
    assert len(wire.encode_frame2d(frame._replace(source_index=0))) > len(payload)   # 0 is sent, not dropped


@pytest.mark.parametrize("index", [-1, 2 ** 63, 1.5, "3", True])
def test_encoder_refuses_a_source_index_the_wire_cannot_carry(index):
    frame = reference_frame(reference_persons(1))._replace(source_index=index)
    with pytest.raises(wire.WireError, match="Frame2D.source_index"):
        wire.encode_frame2d(frame)


def test_decoder_refuses_a_source_index_beyond_int64():
    message = pb.Frame2D()
    message.ParseFromString(wire.encode_frame2d(reference_frame(reference_persons(1))))
    message.source_index = 2 ** 64 - 1
    with pytest.raises(wire.WireError, match="Frame2D.source_index"):
        wire.decode_frame2d(message.SerializeToString())
