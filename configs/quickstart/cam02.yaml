# Lab-bench quickstart: one sensor playing camera 2 of the Pose2Sim recording, models on the CPU.
# PLAIN MODE: no encryption, no authentication; loopback only. Never on a network.
sensor:
  id: cam_02
camera:
  source: ../../.cache/pose2sim/videos/cam02.mp4
  fps: 60
runtime:
  device: cpu
models:
  detector:
    spec: ../../models/pose_detection.spec.yaml
    cpu: ../../models/pose_detection.tflite
  pose:
    spec: ../../models/pose_landmark_full.spec.yaml
    cpu: ../../models/pose_landmark_full.tflite
security:
  mode: plain
sender:
  endpoint: tcp://127.0.0.1:5555
feedback:
  endpoint: tcp://127.0.0.1:5556
