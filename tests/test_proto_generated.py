"""The checked-in generated descriptor is exactly what the pinned protoc makes of the schema, and the message
classes built from it carry every message of the schema."""
import os
import re
import subprocess

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PINNED_PROTOC = os.path.join(REPO, ".cache", "protoc-venv", "bin", "python")


@pytest.mark.skipif(not os.path.exists(PINNED_PROTOC),
                    reason="pinned protoc not installed: run tools/gen_proto.sh once (it makes .cache/protoc-venv)")
def test_generated_module_matches_schema(tmp_path):
    subprocess.run([os.path.join(REPO, "tools", "gen_proto.sh"), str(tmp_path)], check=True)
    with open(os.path.join(REPO, "proto", "edgepose_descriptor.py")) as handle:
        checked_in = handle.read()
    assert (tmp_path / "edgepose_descriptor.py").read_text() == checked_in, "run tools/gen_proto.sh and commit the result"


def test_every_schema_message_has_its_class():
    from edgepose.proto import edgepose_pb2 as pb
    with open(os.path.join(REPO, "proto", "edgepose.proto")) as handle:
        declared = re.findall(r"(?m)^message (\w+)", handle.read())
    assert list(pb.MESSAGES) == declared
    for name in declared:
        message = getattr(pb, name)()
        assert type(message).FromString(message.SerializeToString()) == message
    frame = pb.Frame2D(sensor_id="cam1", capture_ns=5)
    assert not frame.HasField("feedback_age_10us")     # proto3 optional: presence survives on every runtime
    frame.feedback_age_10us = 0
    assert pb.Frame2D.FromString(frame.SerializeToString()).HasField("feedback_age_10us")
    assert pb.ConfigAck.Result.Name(pb.ConfigAck.APPLIED) == "APPLIED"
