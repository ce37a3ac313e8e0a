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
  # A border camera of a zone split sends to each of its zones' backends (OUT/sensors.yaml of `edgepose zones
  # split`; feedback.endpoints likewise): endpoints: ["tcp://zone1.local:5600", "tcp://zone2.local:5610"]
  # (quoted inside [...]: the board's PyYAML 3.13 reads no unquoted host:port there)
