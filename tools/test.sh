#!/usr/bin/env bash
# The test command (README, .ci/run): installs the Python side into .venv (the repo's own folder), fetches the
# real models and test media (cached in models/ and .cache/), then runs the Python 3.7 check, the linter, pytest
# and the board-runtime job. It changes nothing outside the checkout unless asked:
#   tools/test.sh [--with-system-packages] [PYTEST ARGS...]
#   --with-system-packages (or EDGEPOSE_SYSTEM_PACKAGES=1): as root, also install the Debian tools the packaging
#     tests use (tools/ci-apt-packages.sh: systemd-analyze, dpkg, e2fsprogs, chrony). Without it those tests skip
#     with the install line. CI uses it.
set -euo pipefail
cd "$(dirname "$0")/.."

system_packages="${EDGEPOSE_SYSTEM_PACKAGES:-0}"
if [ "${1:-}" = "--with-system-packages" ]; then
  system_packages=1
  shift
fi
if [ "$system_packages" = 1 ] && [ "$(id -u)" != 0 ]; then
  echo "test.sh: --with-system-packages installs Debian packages and needs root (run it with sudo, or drop the flag:" \
       "the tests that need those tools then skip and name the package)" >&2
  exit 2
fi

# Caches too stay in the checkout: pip's downloads, the backend's compiled kernels (backend/jit.py) and
# matplotlib's font cache would otherwise land in the user's home.
export PIP_CACHE_DIR="$PWD/.cache/pip" NUMBA_CACHE_DIR="$PWD/.cache/numba" MPLCONFIGDIR="$PWD/.cache/matplotlib"
python3 -m venv .venv
# quantize: ai-edge-quantizer (no tensorflow), for the int8 tests (tests/helpers_int8_models.py builds the models)
.venv/bin/pip install -q --disable-pip-version-check -e '.[device,backend,dev,quantize]'
export PATH="$PWD/.venv/bin:$PATH"

# The backend's kernels compile on a cold cache (about a minute, backend/warmup.py) beside the downloads below;
# pytest starts once they are cached.
python -c "from edgepose.backend.pipeline import Pipeline; from edgepose.backend.warmup import warm_up; warm_up(Pipeline, 4)" &
warm_up=$!
mkdir -p .cache
tools/test-py37.sh --build-only > .cache/venv37-build.log 2>&1 &   # the board job's venv, beside them too
build37=$!
if [ "$system_packages" = 1 ]; then tools/ci-apt-packages.sh; fi
tools/gen_proto.sh "$(mktemp -d)"            # installs the pinned protoc into .cache/ for the generated-code drift test
edgepose models fetch                         # real models for the real-model tests
tools/fetch-test-media.sh
tools/fetch-pose2sim-demo.sh                  # the public 4-camera recording for the real-recording tests
tools/fetch-shelf-campus.sh ${EDGEPOSE_SHELF_CAMPUS:+--from "$EDGEPOSE_SHELF_CAMPUS"} \
  || echo "test.sh: the Shelf/Campus fixtures could not be fetched (GitHub unreachable?): their tests skip" >&2

wait "$warm_up"
echo "== Python 3.7 check of the code that runs on the board"
vermin -t=3.7- --no-tips --violations --eval-annotations --exclude-regex '_pb2\.py$' proto device cli
echo "== ruff"
ruff check --output-format concise .
echo "== pytest"
# The test files run in parallel (pytest-xdist, whole files per worker: their module fixtures are built once):
# most tests wait on sockets, subprocesses and timers, so 3 workers fit 2 cores (4 were no faster under load).
# The slowest are named in the log: CI should stay under 15 min. Extra arguments pass through (`-n 0`: serial).
python -m pytest -q --durations=15 -n 3 --dist loadfile "$@"
echo "== the board's Python 3.7 / numpy 1.16"
wait "$build37" || { cat .cache/venv37-build.log >&2; echo "test.sh: building .venv37 failed (log above)" >&2; exit 1; }
tools/test-py37.sh
