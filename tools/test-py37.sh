#!/usr/bin/env bash
# The board's runtime on this machine: Python 3.7 with numpy 1.16, protobuf 4.21, PyYAML 5, pyzmq 22, OpenCV 4.1
# and scipy 1.3 (Mendel 5 ships these or older), running the tests of what runs on the board: proto/, device/
# and the CLI. No TFLite runtime wheel on PyPI builds against numpy 1.16, so the interpreter tests skip here
# and run in the main suite. Needs a Python 3.7 (pyenv's, or PYTHON37=/path/to/python3.7).
set -euo pipefail
cd "$(dirname "$0")/.."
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
.venv37/bin/pip install -q --disable-pip-version-check "numpy==1.16.6" "protobuf==4.21.12" "pyyaml==5.4.1" \
  "pyzmq==22.3.0" "opencv-python-headless==4.1.2.30" "scipy==1.3.3" "pytest==7.4.4" "pytest-timeout==2.1.0" "hypothesis==6.79.4"
.venv37/bin/pip install -q --disable-pip-version-check --no-deps -e .
.venv37/bin/python -c 'import numpy; assert numpy.__version__ == "1.16.6", numpy.__version__'
.venv37/bin/python -m pytest -q -p no:cacheprovider tests/test_proto_*.py tests/test_device_*.py tests/test_cli_core.py "$@"
