# Lab-bench quickstart: the backend for the 4 cameras of the public Pose2Sim recording (fetch it first with
# tools/fetch-pose2sim-demo.sh). PLAIN MODE: no encryption, no authentication; loopback only. Never on a network.
calibration: ../../.cache/pose2sim/calibration/Calib_videos.toml
security:
  mode: plain
endpoints:
  frames: tcp://127.0.0.1:5555
  feedback: tcp://127.0.0.1:5556
  skeletons: tcp://127.0.0.1:5557
output:
  jsonl: ../../out/quickstart/poses.jsonl
