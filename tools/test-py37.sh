#!/usr/bin/env bash
# The board's runtime on this machine: Python 3.7 with the versions Mendel 5 (Debian 10) installs, as listed in
# docs/board.md: numpy 1.16.2, protobuf 3.6.1, PyYAML 3.13, pyzmq 17.1.2, SciPy 1.1.0; OpenCV 3.4.3 (Debian's
# python3-opencv 3.2 has no wheel for Python 3.7, 3.4.3 is the oldest there is). It runs the tests of everything
# that runs on the board: proto/, device/, the CLI, provisioning, first boot and the config agent (with its
# trial of restart-class configs). Every test ZeroMQ context is a `ClosingContext` (device/zmq_context.py):
# pyzmq 17's destroy() leaves stale socket handles that close other tests' live sockets when collected
# (ENOTSUP), and a context collected with an open socket blocks in term(). No TFLite
# runtime wheel on PyPI builds against numpy 1.16 (Coral's 2.5 is apt-only), so the interpreter tests skip here
# and run in the main suite. Needs a Python 3.7 (found below, or PYTHON37=/path/to/python3.7).
#   tools/test-py37.sh [--build-only] [PYTEST ARGS...]   (--build-only: build .venv37 and stop; a later run reuses it)
set -euo pipefail
cd "$(dirname "$0")/.."
build_only=0
if [ "${1:-}" = "--build-only" ]; then
  build_only=1
  shift
fi
# The first Python 3.7 found: $PYTHON37, python3.7 on PATH, then pyenv's (PYENV_ROOT or ~/.pyenv).
find_python37() {
  local candidate
  for candidate in "${PYTHON37:-}" "$(command -v python3.7 || true)" \
      $(ls -d "${PYENV_ROOT:-$HOME/.pyenv}"/versions/3.7*/bin/python3.7 2>/dev/null | sort -V -r); do
    if [ -n "$candidate" ] && "$candidate" -c 'import sys; assert sys.version_info[:2] == (3, 7)' 2>/dev/null; then
      echo "$candidate"
      return 0
    fi
  done
  return 1
}
if ! python37="$(find_python37)"; then
  echo "test-py37: SKIPPED, no Python 3.7 here (tried \$PYTHON37, python3.7 on PATH, pyenv): install one" \
       "(pyenv install 3.7.17) or set PYTHON37=/path/to/python3.7; EDGEPOSE_REQUIRE_PY37=1 makes this an error" >&2
  [ "${EDGEPOSE_REQUIRE_PY37:-0}" = 1 ] && exit 1
  exit 0
fi
"$python37" -m venv .venv37
.venv37/bin/pip install -q --disable-pip-version-check "numpy==1.16.2" "protobuf==3.6.1" "six" "pyyaml==3.13" \
  "pyzmq==17.1.2" "opencv-python-headless==3.4.3.18" "scipy==1.1.0" \
  "pytest==7.4.4" "pytest-timeout==2.1.0" "hypothesis==6.79.4"
.venv37/bin/pip install -q --disable-pip-version-check --no-deps -e .
.venv37/bin/python - <<'PY'
import cv2, google.protobuf, numpy, yaml, zmq
found = {"numpy": numpy.__version__, "protobuf": google.protobuf.__version__, "PyYAML": yaml.__version__,
         "pyzmq": zmq.__version__, "OpenCV": cv2.__version__}
wanted = {"numpy": "1.16.2", "protobuf": "3.6.1", "PyYAML": "3.13", "pyzmq": "17.1.2", "OpenCV": "3.4.3"}
assert found == wanted, found
PY
if [ "$build_only" = 1 ]; then exit 0; fi
.venv37/bin/python -m pytest -q -p no:cacheprovider tests/test_proto_*.py tests/test_device_*.py tests/test_cli_core.py \
  tests/test_ops_provision.py tests/test_ops_firstboot.py tests/test_fleet_device.py tests/test_fleet_atomic.py \
  tests/test_fleet_agent.py tests/test_fault_trial.py "$@"
