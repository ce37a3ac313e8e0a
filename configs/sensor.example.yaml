# A sensor under the ceiling: Coral camera at 720p, models from `edgepose models fetch`.
version: 1
sensor:
  id: cam1
camera:
  source: /dev/video0
  width: 1280
  height: 720
  fps: 30
runtime:
  device: auto
models:
  detector:
    spec: ../models/pose_detection.spec.yaml
    cpu: ../models/pose_detection.tflite
  pose:
    spec: ../models/pose_landmark_full.spec.yaml
    cpu: ../models/pose_landmark_full.tflite
feedback:
  endpoint: tcp://backend.local:5556
sender:
  endpoint: tcp://backend.local:5555
