"""A live view of a running backend in Foxglove: `edgepose view` subscribes to the backend's Skeletons3D and
Feedback2D like any consumer and serves them on a Foxglove WebSocket (foxglove-sdk), in the world frame:

- ``/skeletons`` (SceneUpdate): one entity per person id, joints as spheres, bones as lines;
- ``/cameras`` (SceneUpdate): each camera's frustum from the calibration, its name at the centre;
- ``/feedback/<sensor>`` (ImageAnnotations): the feedback skeleton each sensor gets, in its image pixels;
- ``/sensors`` (JSON): per sensor, the age of its newest frame in the last fused set, and whether it was in it.

Open ``ws://HOST:PORT`` in Foxglove with the layout ``docs/foxglove-layout.json``. Nothing here is on the
backend's hot path: it is a separate process.
"""
import json
import logging
import time
from typing import Dict, List, Optional, Sequence

import numpy as np
import zmq
from edgepose.proto import security
from edgepose.proto.camera import Camera
from edgepose.proto.joints import BONES, VIRTUAL_POINTS
from edgepose.proto.topics import MAX_MESSAGE_BYTES, SKELETONS_TOPIC
from edgepose.proto.wire import Feedback2D, Skeletons3D, WireError, decode_feedback2d, decode_skeletons3d

log = logging.getLogger(__name__)

WORLD = "world"
FRUSTUM_DEPTH_M = 0.6
SKELETON_LIFETIME_NS = 500_000_000     # a person not refreshed for half a second disappears
_PALETTE = np.array([[0.90, 0.30, 0.24], [0.20, 0.60, 0.86], [0.18, 0.80, 0.44], [0.95, 0.77, 0.06],
                     [0.61, 0.35, 0.71], [0.10, 0.74, 0.61], [0.90, 0.49, 0.13], [0.93, 0.94, 0.95]])


def _bone_segments(joints: np.ndarray, present: np.ndarray) -> np.ndarray:
    """(segments, 2, 3) bone end points between present joints (virtual neck and hip centre included)."""
    points = np.concatenate([joints, np.stack([joints[[a, b]].mean(axis=0) for a, b in VIRTUAL_POINTS.values()])])
    seen = np.concatenate([present, [present[a] and present[b] for a, b in VIRTUAL_POINTS.values()]])
    pairs = np.array([(b.parent, b.child) for b in BONES])
    keep = seen[pairs[:, 0]] & seen[pairs[:, 1]]
    return points[pairs[keep]]


def frustum_points(camera: Camera, depth_m: float = FRUSTUM_DEPTH_M) -> np.ndarray:
    """(16, 3) line-list points of a camera's frustum in the world: centre to the 4 image corners at
    `depth_m`, then the image rectangle there (lens distortion ignored: it is a picture, not a measurement)."""
    w, h = camera.size
    corners = np.array([[-0.5, -0.5, 1.0], [w - 0.5, -0.5, 1.0], [w - 0.5, h - 0.5, 1.0], [-0.5, h - 0.5, 1.0]])
    rays = np.linalg.solve(camera.K, corners.T).T * depth_m                 # camera frame, z = depth
    centre = -camera.R.T.dot(camera.t)
    far = rays.dot(camera.R) + centre                                       # R^T x + C for each row
    edges = [(centre, corner) for corner in far] + [(far[i], far[(i + 1) % 4]) for i in range(4)]
    return np.array([p for edge in edges for p in edge])


class LiveView:
    """The Foxglove server and its channels; `show_*` turn edgepose messages into Foxglove ones."""

    def __init__(self, cameras: Sequence[Camera], host: str = "127.0.0.1", port: Optional[int] = 8765,
                 record: Optional[str] = None):
        import foxglove
        from foxglove import messages
        from foxglove.channels import ImageAnnotationsChannel, SceneUpdateChannel
        self._m = messages
        self.cameras = list(cameras)
        try:
            self.server = None if port is None else foxglove.start_server(name="edgepose", host=host, port=port)
        except RuntimeError as exc:   # the SDK's error for an address it cannot resolve or bind
            raise ValueError("WebSocket %s:%s: cannot serve there (%s); pick a free address with --host and --port"
                             % (host, port, exc)) from None
        self.port = None if self.server is None else self.server.port
        try:
            self.mcap = None if record is None else foxglove.open_mcap(record, allow_overwrite=True)
        except Exception as exc:   # the SDK raises its own error types for a path it cannot write
            self.close()
            raise ValueError("recording %s: cannot write it (%s); pick a writable path" % (record, exc)) from None
        self._skeletons = SceneUpdateChannel("/skeletons")
        self._cameras = SceneUpdateChannel("/cameras")
        self._feedback = {c.name: ImageAnnotationsChannel("/feedback/" + c.name) for c in self.cameras}
        self._sensors = foxglove.Channel("/sensors", message_encoding="json")
        self._last_capture: Dict[str, int] = {}

    def _point(self, xyz) -> object:
        return self._m.Point3(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]))

    def _color(self, index: int, alpha: float = 1.0) -> object:
        r, g, b = _PALETTE[index % len(_PALETTE)]
        return self._m.Color(r=float(r), g=float(g), b=float(b), a=alpha)

    def _stamp(self, time_ns: int) -> object:
        return self._m.Timestamp(sec=time_ns // 1_000_000_000, nsec=time_ns % 1_000_000_000)

    def show_cameras(self, now_ns: int) -> None:
        """The frusta (sent once a second, so that a client that joins later sees them too)."""
        m = self._m
        entities = [m.SceneEntity(
            timestamp=self._stamp(now_ns), frame_id=WORLD, id="camera/" + cam.name, frame_locked=True,
            lines=[m.LinePrimitive(type=m.LinePrimitiveLineType.LineList, thickness=0.02,
                                   points=[self._point(p) for p in frustum_points(cam)],
                                   color=m.Color(r=0.7, g=0.7, b=0.7, a=1.0))],
            texts=[m.TextPrimitive(pose=m.Pose(position=m.Vector3(**dict(zip("xyz", (-cam.R.T.dot(cam.t)).tolist()))),
                                               orientation=m.Quaternion(x=0, y=0, z=0, w=1)),
                                   billboard=True, font_size=14.0, scale_invariant=True, text=cam.name,
                                   color=m.Color(r=1, g=1, b=1, a=1))])
            for cam in self.cameras]
        self._cameras.log(m.SceneUpdate(entities=entities), log_time=now_ns)

    def show_skeletons(self, skeletons: Skeletons3D, now_ns: int) -> None:
        m = self._m
        entities = []
        for p, pid in enumerate(skeletons.ids.tolist()):
            present = skeletons.conf[p] > 0
            joints = skeletons.joints[p]
            segments = _bone_segments(joints, present)
            entities.append(m.SceneEntity(
                timestamp=self._stamp(skeletons.time_ns), frame_id=WORLD, id="person/%d" % pid,
                lifetime=m.Duration(sec=0, nsec=SKELETON_LIFETIME_NS),
                metadata=[m.KeyValuePair(key="id", value=str(pid))],
                spheres=[m.SpherePrimitive(pose=m.Pose(position=m.Vector3(x=float(x), y=float(y), z=float(z)),
                                                       orientation=m.Quaternion(x=0, y=0, z=0, w=1)),
                                           size=m.Vector3(x=0.06, y=0.06, z=0.06), color=self._color(pid))
                         for (x, y, z) in joints[present].tolist()],
                lines=[m.LinePrimitive(type=m.LinePrimitiveLineType.LineList, thickness=0.03,
                                       points=[self._point(q) for q in segments.reshape(-1, 3)],
                                       color=self._color(pid))]))
        self._skeletons.log(m.SceneUpdate(entities=entities), log_time=now_ns)
        for sid, capture in skeletons.capture_ns.items():
            self._last_capture[sid] = capture
        self._sensors.log(json.dumps({
            sid: {"in_last_set": sid in skeletons.capture_ns,
                  "capture_age_ms": round((now_ns - self._last_capture[sid]) / 1e6, 1) if sid in self._last_capture else None}
            for sid in (c.name for c in self.cameras)}).encode("utf-8"), log_time=now_ns)

    def show_feedback(self, feedback: Feedback2D, now_ns: int) -> None:
        channel = self._feedback.get(feedback.sensor_id)
        if channel is None:
            return
        m = self._m
        persons = feedback.persons
        points = []
        for p, pid in enumerate(persons.ids.tolist()):
            seen = persons.conf[p] > 0
            points.append(m.PointsAnnotation(
                timestamp=self._stamp(feedback.target_ns), type=m.PointsAnnotationType.Points, thickness=6.0,
                points=[m.Point2(x=float(u), y=float(v)) for u, v in persons.joints[p][seen].tolist()],
                outline_color=self._color(pid)))
        channel.log(m.ImageAnnotations(points=points), log_time=now_ns)

    def close(self) -> None:
        if self.server is not None:
            self.server.stop()
        if getattr(self, "mcap", None) is not None:
            self.mcap.close()


def run_view(cameras: Sequence[Camera], skeletons_endpoint: str, feedback_endpoint: str, *,
             socket_security: security.SocketSecurity, server_key: Optional[bytes], host: str, port: Optional[int],
             stop, ready=None, record: Optional[str] = None) -> Dict[str, int]:
    """Subscribe, show, repeat until `stop()` is true; returns the counts of messages shown and dropped.
    `port` None serves no WebSocket; `record` also writes everything shown to that MCAP file (Foxglove opens
    it as it showed live). `ready(port)` is called once the subscriptions are made."""
    view = LiveView(cameras, host, port, record)
    context = zmq.Context()
    sockets: List[zmq.Socket] = []
    counts = {"skeletons": 0, "feedback": 0, "malformed": 0}
    try:
        for endpoint, topics in ((skeletons_endpoint, [SKELETONS_TOPIC]), (feedback_endpoint, [b"fb/"])):
            sub = context.socket(zmq.SUB)
            sockets.append(sub)   # closed below even if its connect fails: context.term() waits for every socket
            sub.setsockopt(zmq.LINGER, 0)
            sub.setsockopt(zmq.MAXMSGSIZE, MAX_MESSAGE_BYTES)
            sub.setsockopt(zmq.RCVHWM, 100)
            for topic in topics:
                sub.setsockopt(zmq.SUBSCRIBE, topic)
            security.secure_client(sub, socket_security, server_key)
            try:
                sub.connect(endpoint)
            except zmq.ZMQError as exc:
                raise ValueError("backend endpoint %s: cannot connect (%s); check --connect and the config's "
                                 "endpoints" % (endpoint, exc)) from None
        poller = zmq.Poller()
        for sub in sockets:
            poller.register(sub, zmq.POLLIN)
        if ready is not None:
            ready(view.port)
        last_cameras = 0
        while not stop():
            now = time.time_ns()
            if now - last_cameras > 1_000_000_000:
                view.show_cameras(now)
                last_cameras = now
            for sub, _ in poller.poll(100):
                parts = sub.recv_multipart()
                try:
                    if len(parts) != 2:
                        raise WireError("expected [topic, payload], got %d parts" % len(parts))
                    if parts[0] == SKELETONS_TOPIC:
                        view.show_skeletons(decode_skeletons3d(parts[1]), time.time_ns())
                        counts["skeletons"] += 1
                    else:
                        view.show_feedback(decode_feedback2d(parts[1]), time.time_ns())
                        counts["feedback"] += 1
                except WireError as exc:
                    counts["malformed"] += 1
                    log.debug("view: dropped a message: %s", exc)
    finally:
        for sub in sockets:
            sub.close()
        context.term()
        view.close()
    return counts

