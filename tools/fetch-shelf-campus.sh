#!/usr/bin/env bash
# Fetch the Shelf/Campus test fixtures into .cache/shelf-campus/ (idempotent, checksums verified):
# the cut-down Shelf and Campus files of open-mmlab/mmpose's test data (Apache-2.0), derived from the Shelf and
# Campus datasets (Belagiannis et al., 2014) and the HRNet 2D detections published with VoxelPose:
#   shelf/calibration_shelf.json, shelf/actorsGT.mat, shelf/pred_shelf_maskrcnn_hrnet_coco.pkl
#   campus/calibration_campus.json, campus/actorsGT.mat, campus/pred_campus_maskrcnn_hrnet_coco.pkl
# Usage: tools/fetch-shelf-campus.sh [--from DIR] [DEST]
#   --from DIR   copy from a local copy (for example a shared data folder) instead of downloading from GitHub
#   DEST         default: .cache/shelf-campus under the repository root (where the tests look first)
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
source_dir=""
if [ "${1:-}" = "--from" ]; then
    source_dir="${2:?fetch-shelf-campus: --from needs a folder holding shelf/ and campus/}"
    shift 2
fi
dest="${1:-$root/.cache/shelf-campus}"
base="https://raw.githubusercontent.com/open-mmlab/mmpose/v0.29.0/tests/data"
declare -A sha256=(
    [shelf/calibration_shelf.json]=0b8a7504c60b30f5a1dbf87d6b476b384903a825fbd533081b57568067457712
    [shelf/actorsGT.mat]=b932e83a38551a8e65e7875633253a637d7bab143aec9412fc6aa58e8ccdd03e
    [shelf/pred_shelf_maskrcnn_hrnet_coco.pkl]=5540c9fc381d90e9fb81299f39ca5244418f232bd15abc67da1cf2e738d34ebb
    [campus/calibration_campus.json]=c1c8abab6ebf3eb5c873b591b7ef5edb9a5eba555ef6c237a0fa3fdc23aefb02
    [campus/actorsGT.mat]=fc923a1979e4756ff87dff71e17b72a73452cf9f562b30457a68d686e7b5fcf5
    [campus/pred_campus_maskrcnn_hrnet_coco.pkl]=d476c66ac2b327b0c0366b307fe578a02907d27a007d31cc22bb0bb18cb6e686
)
for file in "${!sha256[@]}"; do
    out="$dest/$file"
    if [ -s "$out" ] && echo "${sha256[$file]}  $out" | sha256sum --check --status; then
        continue
    fi
    mkdir -p "$(dirname "$out")"
    if [ -n "$source_dir" ]; then
        cp "$source_dir/$file" "$out.part"
    else
        curl --fail --silent --show-error --location --retry 3 -o "$out.part" "$base/$file"
    fi
    if ! echo "${sha256[$file]}  $out.part" | sha256sum --check --status; then
        echo "fetch-shelf-campus: $file does not match its sha256 ${sha256[$file]}: the source changed; remove $out.part and check the source" >&2
        exit 1
    fi
    mv "$out.part" "$out"
done
echo "fetch-shelf-campus: $dest complete"
