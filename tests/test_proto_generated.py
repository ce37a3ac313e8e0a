"""The checked-in generated module is exactly what the pinned protoc makes of the schema."""
import os
import subprocess

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PINNED_PROTOC = os.path.join(REPO, ".cache", "protoc-venv", "bin", "python")


@pytest.mark.skipif(not os.path.exists(PINNED_PROTOC),
                    reason="pinned protoc not installed: run tools/gen_proto.sh once (it makes .cache/protoc-venv)")
def test_generated_module_matches_schema(tmp_path):
    subprocess.run([os.path.join(REPO, "tools", "gen_proto.sh"), str(tmp_path)], check=True)
    with open(os.path.join(REPO, "proto", "edgepose_pb2.py")) as handle:
        checked_in = handle.read()
    assert (tmp_path / "edgepose_pb2.py").read_text() == checked_in, "run tools/gen_proto.sh and commit the result"
