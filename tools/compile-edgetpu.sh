#!/usr/bin/env bash
# Compile the int8 models for the Edge TPU: tools/compile-edgetpu.sh [MODELS_DIR]
#
# Input: pose_landmark_full_int8.tflite and pose_detection_int8.tflite from `edgepose models quantize`.
# Output, beside them: pose_landmark_full_int8_edgetpu.tflite and pose_detection_int8_edgetpu.tflite (the
# names the sensor config's `models.*.edgetpu` entries take) and edgetpu_compiler's .log of each.
#
# Both models in one call, pose net first: co-compiled models share the Edge TPU's parameter cache, and the
# first one given gets it, so the pose net, which runs once per person and frame, keeps its weights on the
# chip while the detector (once a second) streams its own.
#
# What to expect: `edgepose models ops` finds every op of both int8 models on Coral's list and 8-bit (the pose
# net's 140, the detector's 127 after its DEPTH_TO_SPACE rewrite: docs/board.md), so each should compile to one
# edgetpu-custom-op; --show_operations prints what the compiler really mapped, op by op.
#
# edgetpu_compiler comes from Coral's apt repository (package edgetpu-compiler, x86-64 Debian/Ubuntu only),
# which this project's build machines cannot reach; run this where it is installed.
set -euo pipefail

dir="${1:-${EDGEPOSE_MODELS:-$(cd "$(dirname "$0")/.." && pwd)/models}}"
pose="$dir/pose_landmark_full_int8.tflite"
detector="$dir/pose_detection_int8.tflite"

if ! command -v edgetpu_compiler >/dev/null 2>&1; then
    echo "compile-edgetpu: edgetpu_compiler is not installed (it is not on PyPI or Debian): install Coral's" \
         "edgetpu-compiler package from its apt repository on an x86-64 Debian/Ubuntu machine" \
         "(see images/DEPLOY.md, 'Edge TPU models'), then re-run $0 $dir" >&2
    exit 2
fi
for model in "$pose" "$detector"; do
    if [ ! -f "$model" ]; then
        echo "compile-edgetpu: $model is missing: run \`edgepose models quantize --dir $dir\` first" >&2
        exit 1
    fi
done

edgetpu_compiler --show_operations --out_dir "$dir" "$pose" "$detector"

for model in "$pose" "$detector"; do
    compiled="${model%.tflite}_edgetpu.tflite"
    if [ ! -f "$compiled" ]; then
        echo "compile-edgetpu: edgetpu_compiler wrote no $compiled: read its log above" >&2
        exit 1
    fi
    echo "compiled: $compiled"
done
echo "sensor config: models.pose.edgetpu: $dir/pose_landmark_full_int8_edgetpu.tflite," \
     "models.detector.edgetpu: $dir/pose_detection_int8_edgetpu.tflite (cpu: the *_int8.tflite or float files)"
