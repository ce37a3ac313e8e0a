#!/usr/bin/env bash
# Download the real test media into .cache/media/ (idempotent; skips files already there):
#   astronaut.png  from the scikit-image wheel on PyPI (skimage/data/astronaut.png)
#   vtest.avi      from Debian's opencv-doc package (usr/share/doc/opencv-doc/examples/data/vtest.avi)
# Usage: tools/fetch-test-media.sh [DIR]   (default: .cache/media under the repository root)
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
dest="${1:-$root/.cache/media}"
mkdir -p "$dest"
work="$(mktemp -d)"
chmod 755 "$work"  # apt-get download runs as _apt and must be able to write here
trap 'rm -rf "$work"' EXIT
PYTHON="${PYTHON:-python3}"

if [ ! -s "$dest/astronaut.png" ]; then
    "$PYTHON" -m pip download --quiet --no-deps --only-binary :all: -d "$work/skimage" scikit-image
    wheel="$(ls "$work"/skimage/scikit_image-*.whl | head -n 1)"
    "$PYTHON" - "$wheel" "$dest/astronaut.png" <<'PY'
import sys, zipfile
with zipfile.ZipFile(sys.argv[1]) as z, open(sys.argv[2], "wb") as out:
    out.write(z.read("skimage/data/astronaut.png"))
PY
    echo "wrote $dest/astronaut.png"
fi

if [ ! -s "$dest/vtest.avi" ]; then
    (cd "$work" && apt-get download opencv-doc >/dev/null)
    dpkg -x "$work"/opencv-doc_*.deb "$work/opencv-doc"
    found="$(find "$work/opencv-doc" -name vtest.avi | head -n 1)"
    if [ -z "$found" ]; then
        echo "fetch-test-media: vtest.avi not found in the opencv-doc package" >&2
        exit 1
    fi
    if [ -n "$(find "$work/opencv-doc" -name vtest.avi -type l)" ]; then
        found="$(readlink -f "$found")"
    fi
    cp "$found" "$dest/vtest.avi"
    echo "wrote $dest/vtest.avi"
fi
ls -l "$dest"
