"""The sensor's config agent: versioned YAML offers from the fleet, validated, written safely, applied, acked.

The agent connects a DEALER socket out to the fleet's ROUTER (so it works behind NAT), as a CURVE client
that accepts only the fleet's public key, and says hello (id, running version, sha256 of the running
YAML); the socket rebuilds itself after a failed handshake (a rogue or replayed fleet), see `reconnect`.
Each offer is checked like `edgepose config check` (`parse_sensor_config`), must be newer than the
running version (a replayed or stale offer is rejected) and no larger than `MAX_CONFIG_BYTES`; then the
file is replaced atomically (`write_atomic`) and the app applies it: live for keys in `LIVE_KEYS`, by
restarting the pipeline otherwise. A restart must send a frame within `health_timeout_s`, else the agent
puts back the last known good file (`<config>.good`), applies it and reports both. Every offer gets one
`ConfigAck` (version, sha256, APPLIED / REJECTED / ROLLED_BACK, error text).

`poll()` never blocks and runs the app's `apply` in the caller's thread: call it from the inference loop,
so a pipeline restart happens in the thread that owns the interpreters.
"""
import json
import logging
import os
import time
from typing import Any, Callable, Dict, List, Optional

import zmq
from edgepose.proto import edgepose_pb2 as pb
from edgepose.proto import files, security, topics
from edgepose.proto.config import MAX_CONFIG_BYTES, ConfigError, parse_sensor_config
from edgepose.proto.files import text_sha256 as sha256_text
from google.protobuf.message import DecodeError

from .reconnect import HANDSHAKE_IVL_MS, HealingSocket

log = logging.getLogger(__name__)

HELLO, STATUS, ACK, OFFER = topics.FLEET_HELLO, topics.FLEET_STATUS, topics.FLEET_ACK, topics.FLEET_OFFER
RECEIPT = topics.FLEET_RECEIPT
# Keys that change without restarting the pipeline (gains, thresholds, periods, log level).
LIVE_KEYS = frozenset([
    "version", "detector.period_s", "detector.score_threshold", "detector.nms_iou",
    "heatmap.valid_threshold", "heatmap.cov_threshold", "heatmap.cov_window", "heatmap.cov_scale",
    "heatmap.centroid_px",
    "feedback.max_age_s", "feedback.min_iou", "feedback.match_sigma_px", "feedback.min_agreement",
    "feedback.protect_conf", "feedback.alpha", "feedback.beta", "feedback.sigma_floor_px", "feedback.sigma_cap_px",
    "feedback.conf_share", "feedback.snap_px", "feedback.unflip_threshold", "feedback.duplicate_share",
    "logging.level", "logging.interval_s",
    "fleet.status_interval_s", "fleet.health_timeout_s",
])
# Keys of what the process opens once (camera, sockets, keys): a change is applied by exiting non-zero
# after the ack, so that systemd starts the sensor again with the new file.
# "feedback.endpoint" covers feedback.endpoints too (a border camera's list, like sender.endpoints).
PROCESS_PREFIXES = ("sensor.", "camera.", "sender.", "feedback.endpoint", "feedback.enabled", "fleet.endpoint",
                    "security.")


def needs_process_restart(key: str) -> bool:
    return key.startswith(PROCESS_PREFIXES)


# apply(config, changed keys): make `config` the running one; raise (any Exception) when it cannot start.
Apply = Callable[[Dict[str, Any], List[str]], None]


def write_atomic(path: str, text: str) -> None:
    """Replace the config file `path` by `text` crash-safely (`edgepose.proto.files.write_atomic`)."""
    files.write_atomic(path, text.encode("utf-8"))


def changed_keys(old: Dict[str, Any], new: Dict[str, Any], prefix: str = "") -> List[str]:
    """Dotted key paths whose values differ between two effective configs."""
    out = []  # type: List[str]
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += changed_keys(a, b, prefix + key + ".")
        elif a != b:
            out.append(prefix + key)
    return out


def read_temperatures(root: str = "/sys/class/thermal") -> Dict[str, float]:
    """Thermal zone temperatures in degrees C by zone type (the Coral board reports cpu and tpu zones)."""
    temps = {}  # type: Dict[str, float]
    try:
        zones = sorted(os.listdir(root))
    except OSError:
        return temps
    for zone in zones:
        try:
            with open(os.path.join(root, zone, "type")) as handle:
                name = handle.read().strip() or zone
            with open(os.path.join(root, zone, "temp")) as handle:
                temps[name] = int(handle.read().strip()) / 1000.0
        except (OSError, ValueError):
            continue
    return temps


def provisioning_message(status: Dict[str, Any]) -> Any:
    """The first-boot status file's fields (`edgepose.cli.provision.read_status`) as a ProvisioningStatus,
    each text cut to what a hello should carry; fields of the wrong type are left out."""
    def text(key: str, limit: int) -> str:
        value = status.get(key)
        return value[:limit] if isinstance(value, str) else ""

    updated = status.get("updated_ns")
    valid_time = isinstance(updated, int) and not isinstance(updated, bool) and 0 <= updated < 1 << 64
    return pb.ProvisioningStatus(state=text("state", 16), step=text("step", 32), error=text("error", 500),
                                 fix=text("fix", 300), updated_ns=updated if valid_time else 0)


class OfferRejected(ValueError):
    """An offer that is not applied; the message is the ack's error text."""


class AlreadyRunning(Exception):
    """An offer of exactly the running version and text: acked APPLIED again, nothing to do."""


def restore_last_good(config_path: str) -> bool:
    """Put `<config>.good` back over `config_path` when they differ (a config that failed at start-up);
    True when it did, so the caller can exit for systemd to start again with the good one."""
    good = config_path + ".good"
    try:
        with open(good, "rb") as handle:
            text = handle.read()
        with open(config_path, "rb") as handle:
            current = handle.read()
    except OSError:
        return False
    if text == current:
        return False
    files.write_atomic(config_path, text)
    return True


# A restart-class config is on trial until a process has run it healthy: `<config>.trial` holds its version,
# sha256 and how many starts it has had; after MAX_TRIAL_BOOTS starts that did not prove it, `.good` returns.
TRIAL_SUFFIX = ".trial"
MAX_TRIAL_BOOTS = 2


def read_trial(config_path: str) -> Optional[Dict[str, Any]]:
    """The trial record of `config_path`, or None (none, or damaged: then nothing is on trial)."""
    try:
        with open(config_path + TRIAL_SUFFIX, "rb") as handle:
            trial = json.loads(handle.read().decode("utf-8"))
    except (OSError, ValueError):
        return None
    return trial if isinstance(trial, dict) and isinstance(trial.get("boots"), int) else None


def write_trial(config_path: str, trial: Dict[str, Any]) -> None:
    files.write_atomic(config_path + TRIAL_SUFFIX, json.dumps(trial, sort_keys=True).encode("utf-8"))


def end_trial(config_path: str) -> None:
    try:
        os.remove(config_path + TRIAL_SUFFIX)
    except FileNotFoundError:
        pass


def begin_boot(config_path: str) -> bool:
    """Count this start of a config on trial; call before loading the config. A trial whose config was
    already put back (it failed to start) or that used up MAX_TRIAL_BOOTS starts ends ROLLED_BACK with
    `.good` back in place (reported by the next agent). True when `.good` was put back now."""
    trial = read_trial(config_path)
    if trial is None or trial.get("result"):
        return False
    restored = False
    trial["boots"] += 1
    if trial["boots"] > MAX_TRIAL_BOOTS:
        restored = restore_last_good(config_path)
        trial.update(result="ROLLED_BACK", error="version %d did not run healthy in %d starts; rolled back to the "
                     "last known good" % (trial["version"], MAX_TRIAL_BOOTS))
    write_trial(config_path, trial)
    return restored


class _Probation:
    """A config that restarted the pipeline and has not yet sent a frame."""

    def __init__(self, offer: Any, changed: List[str], deadline: float):
        self.offer, self.changed, self.deadline = offer, changed, deadline


class ConfigAgent:
    """The DEALER side of remote configuration for one sensor.

    `config_path` holds the running config (`running`, its text `running_text`); the last known good copy
    is `config_path + ".good"`. `apply` is the app's hook (see `Apply`); `status` returns the figures of a
    `SensorStatus` (fps, frames_dropped, sends_dropped, ...). Call `frame_sent()` for every frame sent (the
    health signal of a restarted pipeline) and `poll()` often. Counters: `applied`, `rejected`,
    `rolled_back`, `malformed`. `exit_requested` is set when an applied config changed a key of
    `PROCESS_PREFIXES`: the app should then exit non-zero so systemd starts it with the new file.
    `provisioning()` gives the board's first-boot status (or None), reported in each hello.
    """

    def __init__(self, endpoint: str, config_path: str, running: Dict[str, Any], running_text: str,
                 apply: Apply, socket_security: security.SocketSecurity, fleet_key: Optional[bytes],
                 status: Optional[Callable[[], Dict[str, Any]]] = None, status_interval_s: float = 5.0,
                 health_timeout_s: float = 20.0, software_version: str = "",
                 context: Optional[zmq.Context] = None, clock: Callable[[], float] = time.monotonic,
                 provisioning: Optional[Callable[[], Optional[Dict[str, Any]]]] = None):
        self.config_path = config_path
        self.good_path = config_path + ".good"
        self.running, self.running_text = running, running_text
        self.sensor_id = running["sensor"]["id"]
        self.status_interval_s = status_interval_s
        self.health_timeout_s = health_timeout_s
        self.software_version = software_version
        self.applied = self.rejected = self.rolled_back = self.malformed = 0
        self.exit_requested = False
        self._apply, self._status, self._clock = apply, status or dict, clock
        self._provisioning = provisioning or (lambda: None)
        self._started = clock()
        self._next_hello = self._started
        self._probation = None  # type: Optional[_Probation]
        self._frames = 0
        self._receipts = False  # the fleet forwards the backend's receipts: they, not `_frames`, prove a config
        # By backend (the fleet's name for it; "" when it reads one): the newest config version it took frames of,
        # None when it took none (a backend the sensor does not send to: another zone's).
        self._received = {}  # type: Dict[str, Optional[int]]
        files.remove_stale_temps(config_path)
        files.remove_stale_temps(self.good_path)
        self._trial = read_trial(config_path)
        self._trial_deadline = None  # type: Optional[float]
        if self._trial is not None and not self._trial.get("result") and self._trial["version"] != running["version"]:
            self._trial.update(result="ROLLED_BACK", error="version %d failed to start; the last known good "
                               "version %d runs" % (self._trial["version"], running["version"]))
        if self._trial is None or not os.path.exists(self.good_path):
            write_atomic(self.good_path, running_text)
        elif not self._trial.get("result"):  # this start runs the config on trial: it must prove itself
            self._trial_deadline = self._started + health_timeout_s
        self._link = HealingSocket(lambda watch: self._connect(context, endpoint, socket_security, fleet_key, watch),
                                   "config agent to %s" % endpoint)

    @staticmethod
    def _connect(context: Optional[zmq.Context], endpoint: str, socket_security: security.SocketSecurity,
                 fleet_key: Optional[bytes], watch: Callable[[zmq.Socket], None]) -> zmq.Socket:
        sock = (context or zmq.Context.instance()).socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.SNDHWM, 16)
        sock.setsockopt(zmq.IMMEDIATE, 1)  # no backlog of stale hellos while the fleet is away
        sock.setsockopt(zmq.MAXMSGSIZE, MAX_CONFIG_BYTES + 64 * 1024)
        sock.setsockopt(zmq.HANDSHAKE_IVL, HANDSHAKE_IVL_MS)
        security.secure_client(sock, socket_security, fleet_key)
        watch(sock)
        try:
            sock.connect(endpoint)
        except zmq.ZMQError as exc:
            sock.close(0)
            raise ValueError("fleet.endpoint: cannot connect to %r (%s); use a ZeroMQ endpoint such as "
                             "tcp://fleet-host:5560" % (endpoint, exc))
        return sock

    @property
    def link(self) -> HealingSocket:
        """The self-healing DEALER (its `peer`, `refusals`, `rebuilds`)."""
        return self._link

    def frame_sent(self) -> None:
        self._frames += 1

    def poll(self) -> None:
        """Send hello/status when due, handle offers that arrived, finish a restart's probation."""
        now = self._clock()
        if self._link.check():  # a new socket: the fleet knows it only once it says hello
            self._next_hello = now
        if now >= self._next_hello:
            self._next_hello = now + self.status_interval_s
            self._send_hello_and_status(now)
        if self._probation is not None:
            self._check_probation(now)
        if self._trial is not None:
            self._check_trial(now)
        while True:
            try:
                parts = self._link.socket.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                break
            self._handle(parts)

    def close(self) -> None:
        self._link.close(0)

    # --- messages ---------------------------------------------------------------------------------------

    def _send(self, kind: bytes, message: Any) -> bool:
        try:
            self._link.socket.send_multipart([kind, message.SerializeToString()], zmq.NOBLOCK)
        except zmq.Again:
            log.debug("fleet not reachable: %s not sent", kind.decode())
            return False
        return True

    def _send_hello_and_status(self, now: float) -> None:
        hello = pb.SensorHello(sensor_id=self.sensor_id, config_version=self.running["version"],
                               config_sha256=sha256_text(self.running_text), software_version=self.software_version)
        provisioning = self._provisioning()
        if provisioning is not None:
            hello.provisioning.CopyFrom(provisioning_message(provisioning))
        self._send(HELLO, hello)
        figures = dict(self._status())
        temps = figures.pop("temperatures_c", None)
        status = pb.SensorStatus(sensor_id=self.sensor_id, time_ns=time.time_ns(), uptime_s=now - self._started,
                                 config_version=self.running["version"], **figures)
        status.temperatures_c.update(read_temperatures() if temps is None else temps)
        self._send(STATUS, status)

    def _ack(self, offer: Any, result: int, error: str = "") -> bool:
        counter = {pb.ConfigAck.APPLIED: "applied", pb.ConfigAck.REJECTED: "rejected",
                   pb.ConfigAck.ROLLED_BACK: "rolled_back"}[result]
        setattr(self, counter, getattr(self, counter) + 1)
        (log.info if result == pb.ConfigAck.APPLIED else log.warning)(
            "config version %d: %s%s", offer.version, pb.ConfigAck.Result.Name(result),
            ": " + error if error else "")
        return self._send(ACK, pb.ConfigAck(sensor_id=self.sensor_id, version=offer.version, sha256=offer.sha256,
                                            result=result, error=error, running_version=self.running["version"]))

    def _handle(self, parts: List[bytes]) -> None:
        if len(parts) in (2, 3) and parts[0] == RECEIPT:   # a third part: the backend's name (a fleet of several)
            self._receipt(parts[1], parts[2].decode("utf-8", "replace")[:200] if len(parts) == 3 else "")
            return
        if len(parts) != 2 or parts[0] != OFFER:
            self._malformed("expected 2 parts [b'offer', ConfigOffer], got %d parts" % len(parts))
            return
        try:
            offer = pb.parse(pb.ConfigOffer, parts[1])
        except DecodeError as exc:
            self._malformed("ConfigOffer does not decode (%s)" % exc)
            return
        self._accept(offer)

    def _receipt(self, payload: bytes, backend: str = "") -> None:
        """A backend's receipt of this sensor's frames, forwarded by the fleet (`backend`: its name there)."""
        try:
            receipt = pb.parse(pb.SensorReceipt, payload)
        except DecodeError as exc:
            self._malformed("SensorReceipt does not decode (%s)" % exc)
            return
        if receipt.sensor_id != self.sensor_id:
            self._malformed("a receipt for sensor %r reached sensor %r" % (receipt.sensor_id[:64], self.sensor_id))
            return
        self._receipts = True
        if receipt.frames > 0 or backend not in self._received:
            self._received[backend] = receipt.config_version if receipt.frames > 0 else None

    def _confirming(self) -> List[str]:
        """The backends whose receipts say they took frames of the running config."""
        return sorted(name for name, version in self._received.items() if version == self.running["version"])

    def _backends_needed(self) -> int:
        """How many backends must confirm: one per sender endpoint, at most as many as the fleet reads."""
        return min(len(self.running["sender"]["endpoints"] or [None]), max(len(self._received), 1))

    def delivered(self) -> bool:
        """Whether frames of the running config reach the backends: by their receipts once the fleet forwards
        receipts (the sensor's own socket cannot tell a backend that takes its frames from one that does not),
        one confirming backend for each sender endpoint (a border camera: each zone's), else by frames its
        sockets took."""
        if self._receipts:
            return len(self._confirming()) >= self._backends_needed()
        return self._frames > 0

    def _undelivered(self) -> str:
        """What a rollback's error says did not take the frames: "" (no receipts: the sensor's own socket),
        "the backend took " (one), or which backends the fleet reads did not confirm (several)."""
        if not self._receipts:
            return ""
        if set(self._received) == {""}:
            return "the backend took "
        confirming = self._confirming()
        missing = sorted(name for name in self._received if name not in confirming)
        return "the backends took from each of its %d sender endpoints (taken by %s; not by %s) " % (
            len(self.running["sender"]["endpoints"] or [None]), ", ".join(confirming) or "none",
            ", ".join(missing))

    def _malformed(self, reason: str) -> None:
        self.malformed += 1
        (log.warning if self.malformed == 1 else log.debug)("fleet message dropped (%d so far): %s",
                                                            self.malformed, reason)

    # --- offers -----------------------------------------------------------------------------------------

    def _check_offer(self, offer: Any) -> Dict[str, Any]:
        """The offer's effective config; OfferRejected with the reason when it must not be applied."""
        if offer.sensor_id != self.sensor_id:
            raise OfferRejected("offer for sensor %r reached sensor %r: the fleet routed it wrongly" % (
                offer.sensor_id, self.sensor_id))
        if self._probation is not None:
            raise OfferRejected("version %d is still starting: offer again when it is acked"
                                % self._probation.offer.version)
        size = len(offer.yaml.encode("utf-8"))
        if size > MAX_CONFIG_BYTES:
            raise OfferRejected("offer: %d bytes, larger than the %d allowed" % (size, MAX_CONFIG_BYTES))
        if sha256_text(offer.yaml) != offer.sha256:
            raise OfferRejected("offer: sha256 %s does not match the YAML text (damaged in transit)"
                                % offer.sha256[:16])
        if offer.version == self.running["version"] and offer.sha256 == sha256_text(self.running_text):
            raise AlreadyRunning()
        if offer.version <= self.running["version"]:
            raise OfferRejected("version %d is not newer than the running version %d: a replayed or stale "
                                "offer; push with a higher version" % (offer.version, self.running["version"]))
        try:
            config = parse_sensor_config(offer.yaml, "offer v%d" % offer.version,
                                         os.path.dirname(os.path.abspath(self.config_path)))
        except ConfigError as exc:
            raise OfferRejected(str(exc))
        if config["version"] != offer.version:
            raise OfferRejected("offer v%d: the YAML says version %d: they must agree"
                                % (offer.version, config["version"]))
        if config["sensor"]["id"] != self.sensor_id:
            raise OfferRejected("offer v%d: sensor.id %r is not this sensor's %r (ids change by re-provisioning)"
                                % (offer.version, config["sensor"]["id"], self.sensor_id))
        return config

    def _accept(self, offer: Any) -> None:
        """Check, write and apply an offer: acked now when rejected, live or failed; after probation else."""
        try:
            config = self._check_offer(offer)
            changed = changed_keys(self.running, config)
            try:
                write_atomic(self.config_path, offer.yaml)
            except OSError as exc:
                raise OfferRejected("cannot write %s: %s" % (self.config_path, exc.strerror or exc))
        except AlreadyRunning:  # the fleet missed the ack (it restarted, or the link dropped): ack again
            self._ack(offer, pb.ConfigAck.APPLIED)
            return
        except OfferRejected as exc:
            self._ack(offer, pb.ConfigAck.REJECTED, str(exc))
            return
        previous = self.running, self.running_text
        try:
            self._apply(config, changed)
        except Exception as exc:  # any failure to start means: back to the last known good
            self._roll_back(offer, previous, "version %d failed to start: %s" % (offer.version, exc))
            return
        self.running, self.running_text = config, offer.yaml
        # A change that needs a new process is proved by that process (its trial), never here: this process
        # still sends to the old endpoint, so a repair of a dead one could never prove itself in it.
        if all(key in LIVE_KEYS for key in changed) or any(needs_process_restart(key) for key in changed):
            self._good(offer, changed)
        else:
            self._frames = 0
            self._probation = _Probation(offer, changed, self._clock() + self.health_timeout_s)

    def _good(self, offer: Any, changed: List[str]) -> None:
        """The running config proved itself: it becomes the last known good; ack APPLIED. A change of what the
        process opens once is proved only by the next process: it is acked APPLIED (written; restarting) and
        goes on trial (`begin_boot`, `_check_trial`), whose end is acked again (APPLIED or ROLLED_BACK)."""
        self.status_interval_s = self.running["fleet"]["status_interval_s"]
        self.health_timeout_s = self.running["fleet"]["health_timeout_s"]
        on_trial = self._trial is not None and not self._trial.get("result")
        if any(needs_process_restart(key) for key in changed):
            # A new restart-class config replaces one still on trial (the repair of a dead endpoint): the old
            # trial must not end after this, or its rollback would put `.good` back over the repair.
            self._trial = None
            write_trial(self.config_path, {"version": offer.version, "sha256": offer.sha256, "boots": 0})
            log.info("config version %d: on trial: the next start proves it, or the last known good comes "
                     "back", offer.version)
            self.exit_requested = True
        elif on_trial:  # a live change on top of a config on trial: the trial goes on, for this version
            self._trial.update(version=offer.version, sha256=offer.sha256)
            write_trial(self.config_path, self._trial)
            log.info("config version %d: stays on trial (the restart-class change it carries is not proven yet)",
                     offer.version)
        else:
            write_atomic(self.good_path, self.running_text)
        self._ack(offer, pb.ConfigAck.APPLIED)
        self._next_hello = self._clock()

    def _check_trial(self, now: float) -> None:
        """Finish the trial of a restart-class config: report how the last one ended, or, health_timeout_s after
        this start, prove this one (frames were sent) or end it (back to `.good`, and exit to restart)."""
        trial = self._trial
        offer = pb.ConfigOffer(version=trial["version"], sha256=trial["sha256"])
        if trial.get("result"):  # decided before this start: tell the fleet (again until it can be sent)
            ack = pb.ConfigAck(sensor_id=self.sensor_id, version=trial["version"], sha256=trial["sha256"],
                               result=pb.ConfigAck.ROLLED_BACK, error=trial["error"],
                               running_version=self.running["version"])
            if self._send(ACK, ack):
                self.rolled_back += 1
                log.warning("config version %d: ROLLED_BACK: %s", trial["version"], trial["error"])
                self._trial = None
                end_trial(self.config_path)
            return
        if now < self._trial_deadline:
            return
        self._trial = None
        if self.delivered():  # ran health_timeout_s and its frames reached the backend: proved
            write_atomic(self.good_path, self.running_text)
            end_trial(self.config_path)
            self._ack(offer, pb.ConfigAck.APPLIED)
        else:
            trial.update(result="ROLLED_BACK", error="version %d sent no frame %swithin %g s of its start; "
                         "rolled back to the last known good" % (
                             trial["version"], self._undelivered(), self.health_timeout_s))
            write_trial(self.config_path, trial)
            restore_last_good(self.config_path)
            self.exit_requested = True

    def _check_probation(self, now: float) -> None:
        probation = self._probation
        if self.delivered():
            self._probation = None
            self._good(probation.offer, probation.changed)
        elif now >= probation.deadline:
            self._probation = None
            previous = self._good_config(), self._read(self.good_path)
            self._roll_back(probation.offer, previous, "version %d sent no frame %swithin %g s" % (
                probation.offer.version, self._undelivered(), self.health_timeout_s))

    def _good_config(self) -> Dict[str, Any]:
        return parse_sensor_config(self._read(self.good_path), self.good_path,
                                   os.path.dirname(os.path.abspath(self.config_path)))

    @staticmethod
    def _read(path: str) -> str:
        with open(path, "rb") as handle:
            return handle.read().decode("utf-8")

    def _roll_back(self, offer: Any, previous: Any, error: str) -> None:
        """Put the last known good config back in force and on disk; ack ROLLED_BACK with both reasons."""
        config, text = previous
        write_atomic(self.config_path, text)
        self.running, self.running_text = config, text
        try:
            self._apply(config, changed_keys(config, {}))
        except Exception as exc:  # the good config failed too: systemd restarts us with the good file
            error += "; the last known good version %d failed as well (%s): exiting" % (config["version"], exc)
            self.exit_requested = True
        else:
            error += "; rolled back to version %d" % config["version"]
        self._ack(offer, pb.ConfigAck.ROLLED_BACK, error)
