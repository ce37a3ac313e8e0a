# edgepose sensor: the packaged default (/etc/edgepose/sensor.yaml). The live config is
# /var/lib/edgepose/sensor.yaml: first boot writes it from the board's provisioning bundle and the fleet's
# config agent updates it; this file is only its starting point.
version: 1
sensor: {id: unprovisioned}
camera: {source: /dev/video0, width: 640, height: 480, fps: 30}
runtime: {device: auto}
models:
  detector:
    spec: /etc/edgepose/models/detector.yaml
    cpu: /etc/edgepose/models/detector.tflite
    edgetpu: /etc/edgepose/models/detector_edgetpu.tflite
  pose:
    spec: /etc/edgepose/models/pose.yaml
    cpu: /etc/edgepose/models/pose.tflite
    edgetpu: /etc/edgepose/models/pose_edgetpu.tflite
sender: {endpoint: "tcp://localhost:5555"}
feedback: {endpoint: "tcp://localhost:5556"}
logging: {level: INFO, interval_s: 5.0}
