#!/usr/bin/env bash
# Regenerates proto/edgepose_pb2.py with the pinned protoc (libprotoc 3.21.6, from grpcio-tools 1.50.0), whose
# output runs on protobuf 4.21 (what the board's Python 3.7 can have) through the newest protobuf.
#   tools/gen_proto.sh            regenerate in place
#   tools/gen_proto.sh OUT_DIR    write the generated module into OUT_DIR instead (the drift test uses this)
# The pinned generator lives in its own venv (.cache/protoc-venv): it needs protobuf < 5, the app does not.
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
venv="$repo/.cache/protoc-venv"
if [ ! -x "$venv/bin/python" ] || ! "$venv/bin/python" -c "import grpc_tools" 2>/dev/null; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q "grpcio-tools==1.50.0"
fi
out="${1:-$repo/proto}"
"$venv/bin/python" -m grpc_tools.protoc -I"$repo/proto" --python_out="$out" "$repo/proto/edgepose.proto"
