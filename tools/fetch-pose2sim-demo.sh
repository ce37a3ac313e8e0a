#!/usr/bin/env bash
# Download a public synchronised multi-camera recording into .cache/pose2sim/ (idempotent):
# Pose2Sim's demo (BSD-3-Clause, from the pose2sim wheels on PyPI): one person balancing, 4 portrait cameras
# (1088 x 1920 px, 60 fps), Qualisys calibration, and an independent OpenPose (BODY_25B) 2D reference per camera.
#   calibration/Calib.qca.txt         the cameras: the session's Qualisys calibration (Pose2Sim 0.8.4, S00_Calibration;
#                                     byte for byte the one 0.4.15 ships), on 1088 x 1920 images
#   calibration/Calib_qualisys.toml   Pose2Sim's own conversion of it (0.4.15): the same cameras, but distortion / 64
#   calibration/Calib_videos.toml     Calib.qca.txt fitted to the videos (`edgepose calibration convert --videos`):
#                                     cam01 and cam02 are 1080 x 1920, the 1088 x 1920 images scaled and padded
#                                     7 px top and bottom (cam03, cam04 as recorded); written when edgepose is found
#   calibration/extrinsics/cam01_ext.png .. cam04_ext.png   the session's 1088 x 1920 extrinsics images (0.8.4)
#   videos/cam01.mp4 .. cam04.mp4      the recording (Pose2Sim 0.8.4, S00_P00_T01_BalancingTrial)
#   pose/cam01_json .. cam04_json      OpenPose JSON of the same frames (cam01.0000.json, ...), made on the
#                                     1088 x 1920 images (eval-video --reference-size 1088x1920)
#   opensim/Balancing_for_IK.trc       Pose2Sim's own triangulation of the trial (TRC, millimetres)
# Usage: tools/fetch-pose2sim-demo.sh [DIR]   (default: .cache/pose2sim under the repository root)
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
dest="${1:-$root/.cache/pose2sim}"
PYTHON="${PYTHON:-python3}"
EDGEPOSE="${EDGEPOSE:-$(command -v edgepose || echo "$root/.venv/bin/edgepose")}"
fit_videos() {
    if [ -x "$EDGEPOSE" ]; then
        "$EDGEPOSE" calibration convert "$dest/calibration/Calib.qca.txt" "$dest/calibration/Calib_videos.toml" \
            --videos "$dest/videos"
    else
        echo "fetch-pose2sim-demo: edgepose not found; for Calib_videos.toml run: edgepose calibration convert" \
             "$dest/calibration/Calib.qca.txt $dest/calibration/Calib_videos.toml --videos $dest/videos"
    fi
}
if [ -s "$dest/calibration/Calib.qca.txt" ] && [ -s "$dest/calibration/Calib_qualisys.toml" ] \
        && [ -s "$dest/calibration/extrinsics/cam04_ext.png" ] \
        && [ -s "$dest/videos/cam04.mp4" ] && [ -d "$dest/pose/cam04_json" ]; then
    [ -s "$dest/calibration/Calib_videos.toml" ] || fit_videos
    echo "fetch-pose2sim-demo: $dest already complete"
    exit 0
fi
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
"$PYTHON" -m pip download --quiet --no-deps --only-binary :all: -d "$work/old" pose2sim==0.4.15
"$PYTHON" -m pip download --quiet --no-deps --only-binary :all: -d "$work/new" pose2sim==0.8.4
"$PYTHON" - "$work" "$dest" <<'PY'
import glob, os, sys, zipfile
work, dest = sys.argv[1], sys.argv[2]
trial = "Pose2Sim/S00_Demo_BatchSession/S00_P00_SingleParticipant/S00_P00_T01_BalancingTrial/"
wanted = {  # wheel -> (prefix in the wheel, folder under dest)
    "old": [("Pose2Sim/Demo/calibration/Calib_qualisys.toml", "calibration/"),
            ("Pose2Sim/Demo/opensim/Balancing_for_IK.trc", "opensim/")],
    "new": [(trial + "videos/", "videos/"), (trial + "pose/", "pose/"),
            ("Pose2Sim/S00_Demo_BatchSession/S00_Calibration/Calib.qca.txt", "calibration/"),
            ("Pose2Sim/S00_Demo_BatchSession/S00_Calibration/extrinsics/ext_cam", "calibration/extrinsics/")],
}
for wheel_dir, entries in wanted.items():
    wheel = glob.glob(os.path.join(work, wheel_dir, "pose2sim-*.whl"))[0]
    with zipfile.ZipFile(wheel) as z:
        for name in z.namelist():
            for prefix, folder in entries:
                if not name.startswith(prefix) or name.endswith(("/", ".old", ".gitkeep")):
                    continue
                rel = name[len(prefix):] if prefix.endswith("/") else os.path.basename(name)
                out = os.path.join(dest, folder, rel)
                os.makedirs(os.path.dirname(out), exist_ok=True)
                with open(out, "wb") as f:
                    f.write(z.read(name))
print("wrote", dest)
PY
fit_videos
ls "$dest" "$dest/videos" "$dest/calibration"
