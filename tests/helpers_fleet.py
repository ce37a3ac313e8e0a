"""Fleet test parts: CURVE keys for every party, the `fleet serve` process, the fleet CLI, a test backend
(CURVE PULL + PUB with an allow-list) and, run as a script, a sensor process: the real app loop
(`device.app.sensor_from_config`, real pipeline, real config agent, real sockets) with the simulated
detector and pose stages of tests/test_device_app.py, so that the gains' effect is known exactly.

    python tests/helpers_fleet.py sensor CONFIG   # runs until SIGTERM; JSON counters on stdout
"""
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import zmq
from edgepose.auth.authenticator import start_authenticator
from edgepose.auth.subscriptions import GuardedPublisher, consumers_only
from edgepose.backend.receipts import ReceiptBook
from edgepose.backend.receiver import bind_socket
from edgepose.device.zmq_context import ClosingContext
from edgepose.proto import keys, security, topics, wire
from helpers_devapp import free_port
from test_device_app import PERSON

HERE = os.path.dirname(os.path.abspath(__file__))
NOSE = 0
WRONG_NOSE_PX = 30.0
IMAGE_HW = (400, 300)   # the image test_device_app's person stands in


class Site:
    """Keys and folders of a test deployment under `root`: the fleet's state folder (its keypair, the
    operator 'admin', its allow-list: sensors/ cam1, admins/ admin), the backend's keypair and allow-list
    (sensors/ cam1, consumers/ viewer and fleet), the sensors cam1 and cam2, a viewer and an intruder."""

    def __init__(self, root: str):
        self.root = root
        self.state = os.path.join(root, "fleet")
        self.keys = os.path.join(root, "keys")
        for folder in ("fleet/keys", "fleet/allowed/sensors", "fleet/allowed/admins", "backend/allowed/sensors",
                       "backend/allowed/consumers", "keys"):
            os.makedirs(os.path.join(root, folder), exist_ok=True)
        keys.generate_keypair("fleet", os.path.join(self.state, "keys"))
        keys.generate_keypair("admin", os.path.join(self.state, "keys"))
        for name in ("backend", "cam1", "cam2", "viewer", "intruder"):
            keys.generate_keypair(name, self.keys)
        self.copy_public(os.path.join(self.state, "keys", "admin.key"), self.fleet_allowed("admins"))
        self.copy_public(self.public("cam1"), self.fleet_allowed("sensors"))
        self.copy_public(self.public("cam1"), self.backend_allowed("sensors"))
        self.copy_public(self.public("viewer"), self.backend_allowed("consumers"))
        self.copy_public(self.public("fleet"), self.backend_allowed("consumers"))  # it reads the receipts

    def fleet_allowed(self, role: str = "") -> str:
        """The fleet's allow-list folder (STATE/allowed), or its folder of `role`."""
        return os.path.join(self.state, "allowed", *([role] if role else []))

    def backend_allowed(self, role: str = "") -> str:
        """The backend's allow-list folder, or its folder of `role`."""
        return os.path.join(self.root, "backend", "allowed", role)

    @staticmethod
    def copy_public(path: str, folder: str) -> None:
        with open(path) as src, open(os.path.join(folder, os.path.basename(path)), "w") as dst:
            dst.write(src.read())

    def public(self, name: str) -> str:
        if name == "fleet":
            return os.path.join(self.state, "keys", "fleet.key")
        return os.path.join(self.keys, name + keys.PUBLIC_SUFFIX)

    def secret(self, name: str) -> str:
        return os.path.join(self.keys, name + keys.SECRET_SUFFIX)

    def security(self, name: str) -> security.SocketSecurity:
        return security.load_security(security.CURVE, self.secret(name), name)


def cli(*args, timeout=30):
    """`edgepose ARGS` as a subprocess: (exit code, stdout, stderr)."""
    done = subprocess.run([sys.executable, "-m", "edgepose.cli"] + [str(a) for a in args], capture_output=True,
                          text=True, timeout=timeout)
    return done.returncode, done.stdout, done.stderr


def start_logged(args, ready: str):
    """`edgepose ARGS` as a subprocess, once its log has said `ready`; (process, log lines so far)."""
    process = subprocess.Popen([sys.executable, "-m", "edgepose.cli"] + [str(a) for a in args],
                               stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    log = []
    for line in process.stderr:
        log.append(line)
        if ready in line:
            break
    assert process.poll() is None, "".join(log)
    return process, log


class Fleet:
    """`edgepose fleet serve` on loopback ports; `command(...)` runs push/status/rollback against it."""

    def __init__(self, site: Site, resend_s: float = 1.0, ports=None, backend=None, config=None):
        self.site = site
        self.port, self.admin_port = ports or (free_port(), free_port())
        self.endpoint = "tcp://127.0.0.1:%d" % self.port
        self.admin_endpoint = "tcp://127.0.0.1:%d" % self.admin_port
        self.process, self.log = start_logged(
            ["fleet", "serve", "--state", site.state, "--endpoint", self.endpoint, "--admin-endpoint",
             self.admin_endpoint, "--resend-s", resend_s] + _backend_args(site, backend, config),
            "fleet serving")
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.process.stderr:
            self.log.append(line)

    def command(self, *args, timeout=30):
        return cli("fleet", *args, "--state", self.site.state, "--admin-endpoint", self.admin_endpoint,
                   timeout=timeout)

    def reply(self):
        """The status reply (sensors, backend), asked in-process as `edgepose fleet status` asks it."""
        from edgepose.fleet.requests import request

        operator = security.load_security(security.CURVE, os.path.join(self.site.state, "keys", "admin.key_secret"),
                                          "operator")
        # 20 s as the other waits here: the default 5 s is a CLI user's patience, and a loaded machine (the CURVE
        # handshake and ZAP of a just-started fleet) can take longer.
        return request(self.admin_endpoint, {"cmd": "status"}, operator, keys.load_public_key(self.site.public("fleet")),
                       20.0)

    def status(self):
        """The status table by sensor."""
        return {row["sensor"]: row for row in self.reply()["sensors"]}

    def wait_for(self, predicate, timeout=20.0):
        """The status table once `predicate(table)` holds, else fail with the last table and the log."""
        deadline = time.monotonic() + timeout
        table = None
        while time.monotonic() < deadline:
            table = self.status()
            if predicate(table):
                return table
            time.sleep(0.2)
        raise AssertionError("fleet status never matched: %s\n%s" % (table, "".join(self.log[-30:])))

    def wait_log(self, text, timeout=20.0):
        """The log once it holds `text` (its stderr is read by a thread, lines come late), else fail."""
        deadline = time.monotonic() + timeout
        while text not in "".join(self.log) and time.monotonic() < deadline:
            time.sleep(0.05)
        log = "".join(self.log)
        assert text in log, "no %r in the fleet's log:\n%s" % (text, "".join(self.log[-30:]))
        return log

    def stop(self):
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


def _backend_args(site: Site, backend, config) -> list:
    """`fleet serve`'s receipts: from `backend` (a list: several, the zones of a split), as `config` (a
    fleet.yaml) says, or none (the sensors' sockets)."""
    if config is not None:
        return ["--config", config]
    if backend is None:
        return ["--backend", "none"]
    backends = backend if isinstance(backend, list) else [backend]
    return [arg for b in backends for arg in ("--backend", "tcp://127.0.0.1:%d" % b.skeletons_port)] + [
        "--backend-key", site.public("backend")]


class Backend:
    """A test backend: CURVE PULL for Frame2D, PUB publishing feedback (the person's true joints) for cam1
    and the skeletons socket publishing the receipts of what arrived (`ReceiptBook`, for a fleet started with
    this backend), with the backend's allow-list, in its own thread; `frames` collects what arrives."""

    def __init__(self, site: Site):
        self.context = ClosingContext()
        sec = site.security("backend")
        self.auth = start_authenticator(self.context, sec, site.backend_allowed(),
                                                 "test backend", log_interval_s=1.0)
        self.pull = self.context.socket(zmq.PULL)
        self.pub = self.context.socket(zmq.PUB)
        for sock, domain in ((self.pull, "frames"), (self.pub, "feedback")):
            sock.setsockopt(zmq.LINGER, 0)
            security.secure_server(sock, sec, domain)
        self.pull.setsockopt(zmq.MAXMSGSIZE, topics.MAX_MESSAGE_BYTES)
        self.frames_port = self.pull.bind_to_random_port("tcp://127.0.0.1")
        self.feedback_port = self.pub.bind_to_random_port("tcp://127.0.0.1")
        self.skeletons = GuardedPublisher(bind_socket(self.context, zmq.XPUB, "tcp://127.0.0.1:*", "skeletons",
                                                      {zmq.XPUB_MANUAL: 1}, sec), self.auth, consumers_only, "skeletons")
        self.skeletons_port = int(self.skeletons.socket.getsockopt_string(zmq.LAST_ENDPOINT).rsplit(":", 1)[1])
        self.receipts = ReceiptBook()
        self.frames = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        next_receipt = time.monotonic()
        while not self._stop.is_set():
            self.skeletons.drain()
            if self.pull.poll(50):
                self.frames.append(wire.decode_frame2d(self.pull.recv()))
                self.receipts.count(self.frames[-1:], time.time_ns())
            if time.monotonic() >= next_receipt:
                next_receipt = time.monotonic() + 0.3
                self.skeletons.send_multipart([topics.RECEIPTS_TOPIC, self.receipts.payload()])
            now = time.time_ns()
            persons = wire.Persons2D(np.concatenate([PERSON.min(0), PERSON.max(0)])[None], np.ones(1),
                                     np.array([3]), PERSON[None], np.ones((1, 17)),
                                     np.full((1, 17, 3), [4.0, 0.0, 4.0]))
            feedback = wire.Feedback2D("cam1", now, now, 0, persons)
            self.pub.send_multipart([topics.feedback_topic("cam1"), wire.encode_feedback2d(feedback)])

    def wait_frames(self, predicate, count=5, timeout=20.0):
        """`count` consecutive newest frames that satisfy `predicate` (else fail)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            recent = self.frames[-count:]
            if len(recent) == count and all(predicate(f) for f in recent):
                return recent
            time.sleep(0.1)
        raise AssertionError("frames never matched; last: %s" % [(f.config_version, _nose_u(f))
                                                                  for f in self.frames[-count:]])

    def close(self):
        self._stop.set()
        self._thread.join(5)
        self.auth.stop()
        self.skeletons.close()
        self.context.close()


def _nose_u(frame):
    return float(frame.persons.joints[0, NOSE, 0]) if len(frame.persons.ids) else None


def nose_u(frame):
    return _nose_u(frame)


def sensor_yaml(site: Site, fleet: Fleet, backend: Backend, images: str, version: int = 1, extra: str = "") -> str:
    return textwrap.dedent("""\
        version: {version}
        sensor: {{id: cam1}}
        camera: {{source: {images}, fps: 20}}
        sender: {{endpoint: "tcp://127.0.0.1:{frames}"}}
        feedback: {{endpoint: "tcp://127.0.0.1:{feedback}", max_age_s: 5.0}}
        logging: {{interval_s: 1.0}}
        security: {{mode: curve, secret_key: {secret}, backend_public_key: {backend_key}, fleet_public_key: {fleet_key}}}
        fleet: {{endpoint: "{fleet_endpoint}", status_interval_s: 0.5, health_timeout_s: 5.0}}
        """).format(version=version, images=images, frames=backend.frames_port, feedback=backend.feedback_port,
                    secret=site.secret("cam1"), backend_key=site.public("backend"), fleet_key=site.public("fleet"),
                    fleet_endpoint=fleet.endpoint) + extra


def write_images(folder: str, count: int = 600) -> str:
    """`count` image files (links to one black PNG): the stages are simulated, only the frame rate matters."""
    import cv2

    os.makedirs(folder, exist_ok=True)
    first = os.path.join(folder, "img_00000.png")
    cv2.imwrite(first, np.zeros(IMAGE_HW + (3,), np.uint8))
    for index in range(1, count):
        os.symlink(first, os.path.join(folder, "img_%05d.png" % index))
    return folder


def start_sensor(config_path: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, os.path.join(HERE, "helpers_fleet.py"), "sensor", config_path],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))


def stop_process(process: subprocess.Popen, timeout: float = 15.0):
    """SIGTERM, then the (stdout, stderr) of the finished process."""
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
    try:
        return process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        return process.communicate()


# --- the sensor process with simulated stages (those of tests/test_device_app.py) ------------------------

def _sensor_main(config_path: str) -> int:
    import logging

    from edgepose.device.app import sensor_from_config
    from edgepose.proto.config import load_sensor_config

    logging.basicConfig(level="INFO", format="%(asctime)s %(name)s %(levelname)s %(message)s")
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    from test_device_app import FixedDetector, GaussianPose

    # The nose gets a stronger wrong peak WRONG_NOSE_PX to the right: fused with the feedback (the true nose)
    # at the default gains the true peak wins; with alpha = beta = 0 (no feedback weight) the wrong one.
    pose = GaussianPose(wrong_nose=np.array([WRONG_NOSE_PX, 0.0]))
    final = sensor_from_config(load_sensor_config(config_path), stages=lambda: (FixedDetector(), pose, 7),
                               stop=stop, config_path=config_path)
    print(json.dumps(final, sort_keys=True), flush=True)
    return 3 if final.get("restart") else 0


if __name__ == "__main__":
    sys.path.insert(0, HERE)
    if len(sys.argv) == 3 and sys.argv[1] == "sensor":
        sys.exit(_sensor_main(sys.argv[2]))
    sys.exit("usage: helpers_fleet.py sensor CONFIG")
