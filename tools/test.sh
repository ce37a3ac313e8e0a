#!/usr/bin/env bash
# The test command (README, .ci/run): installs everything the tests need into .venv, fetches the real models
# and test media (cached in models/ and .cache/), then runs the Python 3.7 check, the linter and pytest.
set -euo pipefail
cd "$(dirname "$0")/.."

python3 -m venv .venv
.venv/bin/pip install -q --disable-pip-version-check -e '.[device,backend,dev]'
export PATH="$PWD/.venv/bin:$PATH"

if [ -x tools/ci-apt-packages.sh ]; then tools/ci-apt-packages.sh; fi
tools/gen_proto.sh "$(mktemp -d)"            # installs the pinned protoc for the generated-code drift test
edgepose models fetch                         # real models for the real-model tests
if [ -x tools/fetch-test-media.sh ]; then tools/fetch-test-media.sh; fi

echo "== Python 3.7 check of the code that runs on the board"
vermin -t=3.7- --no-tips --violations --eval-annotations --exclude-regex '_pb2\.py$' proto device cli
echo "== ruff"
ruff check --output-format concise .
echo "== pytest"
python -m pytest -q "$@"
echo "== the board's Python 3.7 / numpy 1.16"
tools/test-py37.sh
