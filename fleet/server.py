"""The fleet endpoint: desired config per sensor, offers to the sensors' config agents, acks and status.

Sensors connect out to a ROUTER (CURVE server; only keys in `STATE/allowed/sensors/` get in, and a sensor
may speak only for the id its key file is named after). Each hello or status that reports a version
older than the desired one gets the desired config offered (again after `resend_s` while unacked); acks
are recorded in the history. Operators talk to a REP socket (JSON requests, CURVE with the keys of
`STATE/allowed/admins/`, loopback by default; in plain mode an owner-only ipc:// socket in the state folder, never
TCP): push, status, rollback. In plain mode the sensors' ROUTER binds loopback unless given an address.
The state folder holds, atomically written, `sensors/ID.json` (history of offered configs with their
acks) and `all.json` (the config for all, given to sensors that show up later).
"""
import json
import logging
import os
import threading
import time
from typing import Any, Dict, List, Optional, Sequence

import zmq
from edgepose.auth import allowlist
from edgepose.auth.authenticator import Authenticator
from edgepose.backend.receipts import RECEIPT_INTERVAL_S
from edgepose.device.reconnect import ABSENT, HealingSocket
from edgepose.device.sender import connect_socket
from edgepose.proto import edgepose_pb2 as pb
from edgepose.proto import security, topics
from edgepose.proto.config import MAX_CONFIG_BYTES
from edgepose.proto.config_schema import identifier
from google.protobuf.message import DecodeError

from .desired import FleetState, file_version, render_offer
from .requests import ADMIN_ENDPOINT, FleetError, operator_endpoint, parse_request, require

log = logging.getLogger(__name__)

HELLO, STATUS, ACK, OFFER = topics.FLEET_HELLO, topics.FLEET_STATUS, topics.FLEET_ACK, topics.FLEET_OFFER
RECEIPT = topics.FLEET_RECEIPT
SILENT_AFTER_S = 3 * RECEIPT_INTERVAL_S   # a backend whose receipts stopped this long took nothing
SENSORS_DOMAIN, ADMIN_DOMAIN = "sensors", "admin"
ALLOWED = "allowed"    # STATE/allowed/{sensors,admins}/NAME.key: who may talk to the fleet, per role
OLD_ADMINS = "admins"  # STATE/admins/: the operators' folder of before the role layout (`edgepose keys migrate`)
# Plain mode cannot tell a sensor from a scanner: at most this many ids without state are tracked in memory.
MAX_UNPROVISIONED = 256
RESULTS = {pb.ConfigAck.APPLIED: "APPLIED", pb.ConfigAck.REJECTED: "REJECTED",
           pb.ConfigAck.ROLLED_BACK: "ROLLED_BACK"}


class FleetServer:
    """The ROUTER for the sensors and the REP for the operators, served by `run()` until `stop` is set."""

    def __init__(self, state_dir: str, endpoint: str, admin_endpoint: str = ADMIN_ENDPOINT,
                 socket_security: Optional[security.SocketSecurity] = None, allowed_dir: Optional[str] = None,
                 resend_s: float = 10.0, offline_after_s: float = 15.0,
                 log_interval_s: float = 5.0, reload_s: float = 1.0, backend_endpoints: Sequence[str] = (),
                 backend_key: Optional[bytes] = None, receipts_timeout_s: float = 5.0):
        self.state = FleetState(state_dir)
        self.resend_s, self.offline_after_s = resend_s, offline_after_s
        self.sensors: Dict[str, Dict[str, Any]] = {}
        self.dropped = 0   # sensor messages refused (counted and logged by `_drop`)
        self.handled = 0   # sensor messages taken; every message on the ROUTER is one or the other
        self.stop = threading.Event()
        socket_security = socket_security or security.SocketSecurity(security.PLAIN)
        plain = not socket_security.curve
        admin_endpoint = operator_endpoint(admin_endpoint, state_dir, plain)
        self.context = zmq.Context()
        self.auth: Optional[Authenticator] = None
        if socket_security.curve:  # sensors/ID.key speak for sensor ID on the ROUTER; admins/ on the REP
            folders = allowlist.role_folders(allowed_dir or os.path.join(state_dir, ALLOWED), allowlist.FLEET_ROLES,
                                             os.path.join(state_dir, OLD_ADMINS))
            self.auth = Authenticator(self.context, folders,
                                      {SENSORS_DOMAIN: (allowlist.SENSORS,), ADMIN_DOMAIN: (allowlist.ADMINS,)},
                                      "fleet", log_interval_s, reload_s)
        self.router = self._bind(zmq.ROUTER, topics.bind_endpoint(endpoint, plain), socket_security, SENSORS_DOMAIN)
        self.router.setsockopt(zmq.MAXMSGSIZE, 64 * 1024)
        old_umask = os.umask(0o177)  # an ipc:// socket file is created 0600: only the fleet's user connects
        try:
            self.admin = self._bind(zmq.REP, admin_endpoint, socket_security, ADMIN_DOMAIN)
        finally:
            os.umask(old_umask)
        if admin_endpoint.startswith("ipc://"):
            os.chmod(admin_endpoint[len("ipc://"):], 0o600)
        self.admin.setsockopt(zmq.MAXMSGSIZE, MAX_CONFIG_BYTES + 64 * 1024)
        if self.auth is not None:
            self.auth.watch(self.router, self.admin)
        self.endpoint = self.router.getsockopt_string(zmq.LAST_ENDPOINT)
        self.admin_endpoint = self.admin.getsockopt_string(zmq.LAST_ENDPOINT)
        # The backends' receipts (a consumer of each one's skeletons socket), by endpoint; with several (the zones
        # of a split) each receipt forwarded names its backend, and a backend silent for SILENT_AFTER_S is
        # forwarded as one that took nothing, so that a border sensor's agent knows what to wait for.
        self.backends: Dict[str, HealingSocket] = {}
        self.receipts_timeout_s = receipts_timeout_s
        self._started = time.monotonic()
        self._received: Dict[str, float] = {}         # endpoint -> when its receipts last came (absent: never)
        self._refusals_then: Dict[str, int] = {}      # endpoint -> its link's failed handshakes by its last receipts
        self._backend_said: Dict[str, str] = {}       # endpoint -> the last state logged
        self._silence_sent = 0.0
        for backend in dict.fromkeys(backend_endpoints):
            self.backends[backend] = HealingSocket(
                lambda watch, backend=backend: self._subscribe_receipts(backend, socket_security, backend_key, watch),
                "fleet receipts from %s" % backend)
            self._refusals_then[backend] = 0

    def _subscribe_receipts(self, endpoint: str, socket_security: security.SocketSecurity,
                            backend_key: Optional[bytes], watch: Any) -> zmq.Socket:
        options = {zmq.LINGER: 0, zmq.MAXMSGSIZE: topics.MAX_MESSAGE_BYTES, zmq.SUBSCRIBE: topics.RECEIPTS_TOPIC}
        return connect_socket(self.context, zmq.SUB, endpoint, options, "fleet serve --backend",
                              "tcp://backend-host:5557", socket_security, backend_key, watch)

    def _bind(self, kind: int, endpoint: str, socket_security: security.SocketSecurity, domain: str) -> zmq.Socket:
        sock = self.context.socket(kind)
        sock.setsockopt(zmq.LINGER, 0)
        security.secure_server(sock, socket_security, domain)
        try:
            sock.bind(endpoint)
        except zmq.ZMQError as exc:
            sock.close(0)  # first: close() terms the context, which waits for every socket made on it
            self.close()
            raise ValueError("fleet endpoint %r: cannot bind (%s); pick a free address" % (endpoint, exc))
        return sock

    def close(self) -> None:
        if self.auth is not None:
            self.auth.stop()
        for name in ("router", "admin"):
            sock = getattr(self, name, None)
            if sock is not None:
                sock.close(0)
        for link in getattr(self, "backends", {}).values():
            link.close(0)
        self.context.term()

    def run(self) -> None:
        poller = zmq.Poller()
        poller.register(self.router, zmq.POLLIN)
        poller.register(self.admin, zmq.POLLIN)
        log.info("fleet serving sensors on %s, operators on %s", self.endpoint, self.admin_endpoint)
        while not self.stop.is_set():
            ready = dict(poller.poll(200))
            if self.router in ready:
                self._drain_router()
            if self.admin in ready:
                self._answer_admin()
            for name, link in self.backends.items():
                self._take_receipts(name, link)
                self._log_backend_state(name)
            if len(self.backends) > 1:
                self._report_silent_backends()
            self._resend_due()

    # --- the backend's receipts -----------------------------------------------------------------------------

    def _take_receipts(self, name: str, link: HealingSocket) -> None:
        """Record each sensor's receipt from backend `name` (config version, frames taken, rate) and forward it
        to the sensor, one for every sensor heard from (frames=0 when the backend took none): its config agent
        proves a new config by it, not by its own socket."""
        link.check()
        while True:
            try:
                parts = link.socket.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return
            try:
                if len(parts) != 2 or parts[0] != topics.RECEIPTS_TOPIC:
                    raise DecodeError("expected [%r, BackendReceipts], got %d parts" % (topics.RECEIPTS_TOPIC, len(parts)))
                message = pb.parse(pb.BackendReceipts, parts[1])
            except DecodeError as exc:
                self._drop("backend receipts: %s" % exc)
                continue
            taken = {r.sensor_id: r for r in message.sensors}
            now = self._received[name] = time.monotonic()
            self._refusals_then[name] = link.refusals
            for sid, sensor in self.sensors.items():
                receipt = taken.get(sid) or pb.SensorReceipt(sensor_id=sid)
                receipts = sensor.setdefault("receipts", {})
                before = receipts.get(name)
                fps = None
                if before is not None and before["version"] == receipt.config_version and receipt.frames >= before["frames"]:
                    fps = (receipt.frames - before["frames"]) / max(now - before["at"], 1e-3)
                receipts[name] = {"version": receipt.config_version, "frames": receipt.frames, "at": now, "fps": fps}
                self._forward_receipt(sensor, receipt, name)

    def _forward_receipt(self, sensor: Dict[str, Any], receipt: Any, name: str) -> None:
        """`[RECEIPT, SensorReceipt]` to the sensor, with the backend's name as a third part when there are
        several backends."""
        parts = [sensor["routing"], RECEIPT, receipt.SerializeToString()]
        if len(self.backends) > 1:
            parts.append(name.encode("utf-8"))
        try:
            self.router.send_multipart(parts, zmq.NOBLOCK)
        except zmq.ZMQError as exc:
            log.debug("receipt to %s not sent: %s", receipt.sensor_id, exc)

    def _report_silent_backends(self) -> None:
        """Every RECEIPT_INTERVAL_S, for each backend whose receipts stopped for SILENT_AFTER_S (down, or not
        reachable): a receipt of no frames to every sensor, named after it."""
        now = time.monotonic()
        if now - self._silence_sent < RECEIPT_INTERVAL_S:
            return
        self._silence_sent = now
        for name in self.backends:
            heard = self._received.get(name, self._started)
            if now - heard >= SILENT_AFTER_S:
                for sid, sensor in self.sensors.items():
                    self._forward_receipt(sensor, pb.SensorReceipt(sensor_id=sid), name)

    def backend_state(self) -> Dict[str, Any]:
        """Where sender health comes from: {"endpoint", "state", "detail", "backends"}; state "receipts" (every
        backend's receipts arrive), "silent" (a backend configured sent none within receipts_timeout_s: the
        sensors it serves then judge by their own sockets, and the detail says why) or "off" (no backend
        configured); "backends": the same per backend."""
        if not self.backends:
            return {"endpoint": None, "state": "off", "detail": "no backend configured (backend.endpoint null or "
                    "--backend none): each sensor judges a new config by its own socket, which cannot tell a "
                    "dead or foreign endpoint from the backend", "backends": []}
        each = [self._one_backend_state(name) for name in self.backends]
        silent = [b for b in each if b["state"] == "silent"]
        return {"endpoint": ", ".join(self.backends), "state": "silent" if silent else "receipts",
                "detail": "; ".join(("%s: %s" % (b["endpoint"], b["detail"]) if len(each) > 1 else b["detail"])
                                    for b in (silent or each)),
                "backends": each}

    def _one_backend_state(self, name: str) -> Dict[str, Any]:
        now = time.monotonic()
        last = self._received.get(name)
        if last is not None and now - last < self.receipts_timeout_s:
            return {"endpoint": name, "state": "receipts", "detail": "last receipts %.1f s ago" % (now - last)}
        link = self.backends[name]
        if link.peer == ABSENT:
            why = "nothing listens there (is `edgepose backend run` up, at this address?)"
        elif link.refusals > self._refusals_then[name]:
            why = ("the handshake failed %d time(s): file the fleet's fleet.key in the backend's "
                   "allowed_keys_dir/consumers/ (`edgepose keys allow consumers fleet ...`) and check that "
                   "backend.public_key is that backend's key" % (link.refusals - self._refusals_then[name]))
        else:
            why = "connected, but no receipts arrive (is it an edgepose backend's skeletons socket?)"
        return {"endpoint": name, "state": "silent",
                "detail": "no receipts for %.0f s: %s; until they come the sensors judge new configs by their "
                          "own sockets" % (now - (last if last is not None else self._started), why)}

    def _log_backend_state(self, name: str) -> None:
        """Log when a backend's receipts start, or stop for receipts_timeout_s (once per change)."""
        state = self._one_backend_state(name)
        if state["state"] == self._backend_said.get(name):
            return
        if state["state"] == "silent" and time.monotonic() - self._started < self.receipts_timeout_s:
            return
        self._backend_said[name] = state["state"]
        (log.info if state["state"] == "receipts" else log.warning)("fleet: backend %s: %s: %s", name,
                                                                    state["state"], state["detail"])

    # --- sensors ------------------------------------------------------------------------------------------

    def _drop(self, reason: str) -> None:
        self.dropped += 1
        (log.warning if self.dropped == 1 else log.debug)("fleet message dropped (%d so far): %s",
                                                          self.dropped, reason)

    def _drain_router(self) -> None:
        while True:
            try:
                parts = self.router.recv_multipart(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return
            if len(parts) != 3:
                self._drop("expected [kind, payload], got %d parts" % (len(parts) - 1))
                continue
            routing, kind, payload = parts[0].bytes, parts[1].bytes, parts[2].bytes
            key_name = None
            if self.auth is not None:
                who = self.auth.identify(parts[1])
                if who is None:
                    self._drop("a message from a key removed from the allow-list since it connected: refused")
                    continue
                key_name = who[1]
            self._handle(routing, kind, payload, key_name)

    def _handle(self, routing: bytes, kind: bytes, payload: bytes, key_name: Optional[str]) -> None:
        types = {HELLO: pb.SensorHello, STATUS: pb.SensorStatus, ACK: pb.ConfigAck}
        if kind not in types:
            self._drop("unknown message kind %r" % kind[:20])
            return
        try:
            message = pb.parse(types[kind], payload)
        except DecodeError as exc:
            self._drop("%s does not decode (%s)" % (kind.decode(), exc))
            return
        sid = message.sensor_id
        if key_name is not None and sid != key_name:
            self._drop("a client with key %s.key said it is sensor %r: refused" % (key_name, sid))
            return
        if identifier(sid) is not None:
            self._drop("sensor_id %r is not a sensor id (%s)" % (sid[:70], identifier(sid)))
            return
        if sid not in self.sensors and not self._provisioned(sid) and self._unprovisioned() >= MAX_UNPROVISIONED:
            self._drop("sensor %r is not provisioned and %d such ids are tracked already: push a config to it "
                       "to provision it" % (sid, MAX_UNPROVISIONED))
            return
        sensor = self.sensors.setdefault(sid, {"offered": None, "offered_at": 0.0, "last_ack": None})
        sensor.update(routing=routing, last_seen=time.monotonic())
        if kind == HELLO:
            sensor.update(version=message.config_version, sha256=message.config_sha256,
                          software=message.software_version, provisioning=_provisioning(message))
            try:
                self._give_all(sid, message.config_version)
                self._reconcile(sid, message.config_version, message.config_sha256)
            except FleetError as exc:
                self._drop("sensor %s runs v%d, no config can be offered above it: %s"
                           % (sid, message.config_version, exc))
                return
        elif kind == STATUS:
            sensor.update(version=message.config_version, fps=message.fps, frames_dropped=message.frames_dropped,
                          sends_dropped=message.sends_dropped, uptime_s=message.uptime_s,
                          temperatures_c=dict(message.temperatures_c))
        else:
            result = RESULTS.get(message.result, "UNSPECIFIED")
            sensor.update(version=message.running_version,
                          last_ack={"version": message.version, "result": result, "error": message.error})
            offered = self.state.record_ack(sid, message.version, result, message.error)
            # An ack of a version never offered here is noise (a replay, a flood): not worth the journal.
            (log.info if offered else log.debug)("sensor %s: config v%d %s%s", sid, message.version, result,
                                                 ": " + message.error[:200] if message.error else "")
        self.handled += 1
        self._offer_if_behind(sid)

    def _reconcile(self, sid: str, running: int, sha256: str) -> None:
        """An unacked desired config that the sensor's hello shows running (its ack was lost) is marked
        applied; one whose version the sensor already runs past (pushed before the fleet heard from it) is
        offered again above the running version."""
        entry = self.state.desired(sid)
        if entry is None or entry["result"] is not None:
            return
        if entry["sha256"] == sha256:
            self.state.record_ack(sid, entry["version"], "APPLIED", "")
        elif running >= entry["version"]:
            version = running + 1
            self.state.record_ack(sid, entry["version"], "SUPERSEDED", "renumbered v%d: the sensor runs v%d"
                                  % (version, running))
            self.state.add(sid, render_offer(entry["yaml"], sid, version), version, entry["origin"])

    def _provisioned(self, sid: str) -> bool:
        """Whether `sid` may have state on disk: in curve mode every admitted sensor (its key file names it);
        in plain mode only ids the state already holds (an operator pushed to them)."""
        return self.auth is not None or sid in self.state.history

    def _unprovisioned(self) -> int:
        return sum(1 for sid in self.sensors if not self._provisioned(sid))

    def _give_all(self, sid: str, running: int) -> None:
        """A provisioned sensor with no history of its own gets the config for all, as a version above its
        own (in plain mode an id that only said hello gets no state file: push to it by name)."""
        if sid not in self.state.history and self.state.all is not None and self._provisioned(sid):
            version = max(self.state.all["version"], running + 1)
            self.state.add(sid, render_offer(self.state.all["yaml"], sid, version), version, "all")

    def _offer_if_behind(self, sid: str, force: bool = False) -> None:
        sensor, entry = self.sensors.get(sid), self.state.desired(sid)
        if sensor is None or entry is None or entry["result"] is not None:
            return
        if sensor.get("version", 0) >= entry["version"]:
            return
        now = time.monotonic()
        if not force and sensor["offered"] == entry["version"] and now - sensor["offered_at"] < self.resend_s:
            return
        offer = pb.ConfigOffer(sensor_id=sid, version=entry["version"], yaml=entry["yaml"], sha256=entry["sha256"])
        try:
            self.router.send_multipart([sensor["routing"], OFFER, offer.SerializeToString()], zmq.NOBLOCK)
        except zmq.ZMQError as exc:
            log.debug("offer to %s not sent: %s", sid, exc)
            return
        sensor.update(offered=entry["version"], offered_at=now)

    def _resend_due(self) -> None:
        for sid in list(self.sensors):
            if self._online(self.sensors[sid]):
                self._offer_if_behind(sid)

    def _received_fps(self, sensor: Dict[str, Any]) -> Optional[float]:
        """Frames per second the backend took from this sensor (None without a backend link or a recent receipt);
        with several backends, the lowest rate of those that take its frames (a border camera's zones)."""
        rates = []
        for receipt in sensor.get("receipts", {}).values():
            if time.monotonic() - receipt["at"] <= self.offline_after_s:
                rates.append(receipt["fps"] if receipt["fps"] is not None else (0.0 if not receipt["frames"] else None))
        known = [rate for rate in rates if rate is not None]
        taking = [rate for rate in known if rate > 0]
        return min(taking) if taking else (max(known) if known else None)

    def _online(self, sensor: Dict[str, Any]) -> bool:
        return time.monotonic() - sensor["last_seen"] < self.offline_after_s

    # --- operators ----------------------------------------------------------------------------------------

    def _answer_admin(self) -> None:
        try:
            frame = self.admin.recv(zmq.NOBLOCK, copy=False)
            if self.auth is not None and self.auth.identify(frame) is None:
                raise FleetError("this operator key was removed from the admins' allow-list")
            request = parse_request(frame.bytes)
            command = {"push": self.push, "status": self.status, "rollback": self.rollback}.get(request.get("cmd"))
            if command is None:
                raise FleetError("unknown command %r: push, status or rollback" % request.get("cmd"))
            reply = dict(command(**{k: v for k, v in request.items() if k != "cmd"}), ok=True)
        except zmq.Again:
            return
        except (FleetError, ValueError, TypeError) as exc:
            reply = {"ok": False, "error": str(exc)}
        except Exception as exc:  # a request must never take the fleet down; the reply says what broke
            log.exception("admin request failed")
            reply = {"ok": False, "error": "internal error: %s: %s" % (type(exc).__name__, exc)}
        self.admin.send(json.dumps(reply).encode("utf-8"))

    def _known(self) -> List[str]:
        return sorted(set(self.state.history) | set(self.sensors))

    def _provisioned_known(self) -> List[str]:
        return [sid for sid in self._known() if self._provisioned(sid)]

    def _base_version(self, sid: str) -> int:
        entry = self.state.desired(sid)
        return max(self.sensors.get(sid, {}).get("version", 0), entry["version"] if entry else 0)

    def push(self, yaml_text: str, sensor: Optional[str] = None, to_all: bool = False) -> Dict[str, Any]:
        """Make `yaml_text` the desired config of one sensor or of all; returns the versions given."""
        require(yaml_text, str, "push: yaml_text (the config file's text)")
        require(to_all, bool, "push: to_all")
        if sensor is not None:
            require(sensor, str, "push: sensor")
            if identifier(sensor) is not None:
                raise FleetError("push: sensor %r is not a sensor id (%s)" % (sensor[:70], identifier(sensor)))
        if (sensor is None) == (not to_all):
            raise FleetError("push needs exactly one of --sensor ID or --all")
        if len(yaml_text.encode("utf-8")) > MAX_CONFIG_BYTES:
            raise FleetError("the config is %d bytes, larger than the %d allowed"
                             % (len(yaml_text.encode("utf-8")), MAX_CONFIG_BYTES))
        targets = [sensor] if sensor is not None else self._provisioned_known()
        asked = file_version(yaml_text)
        base = max([self._base_version(sid) for sid in targets] + [self.state.all["version"] if to_all and
                                                                   self.state.all else 0])
        if asked is not None and asked <= base:
            raise FleetError("version %d is not above the current version %d: raise it or leave `version` "
                             "out of the file to bump it automatically" % (asked, base))
        version = asked if asked is not None else base + 1
        rendered = {sid: render_offer(yaml_text, sid, version) for sid in targets}
        if to_all:
            render_offer(yaml_text, "any-sensor", version)
            self.state.set_all(yaml_text, version)
        for sid, text in rendered.items():
            self.state.add(sid, text, version, "all" if to_all else "push")
            self._offer_if_behind(sid, force=True)
        return {"version": version, "sensors": sorted(rendered)}

    def rollback(self, sensor: str) -> Dict[str, Any]:
        """Offer again, as a new version, the config applied before the one the sensor runs now."""
        require(sensor, str, "rollback: sensor")
        history = self.state.history.get(sensor)
        if not history:
            raise FleetError("sensor %r has no config history here: push one first" % sensor)
        running = self.sensors.get(sensor, {}).get("version")
        applied = [e for e in history if e["result"] == "APPLIED" and (running is None or e["version"] < running)]
        if running is None:
            applied = applied[:-1]
        if not applied:
            raise FleetError("sensor %r: no earlier applied config to roll back to" % sensor)
        target = applied[-1]
        version = self._base_version(sensor) + 1
        self.state.add(sensor, render_offer(target["yaml"], sensor, version), version,
                       "rollback to v%d" % target["version"])
        self._offer_if_behind(sensor, force=True)
        return {"version": version, "sensors": [sensor], "rolled_back_to": target["version"]}

    def status(self) -> Dict[str, Any]:
        """One row per known sensor (see `edgepose fleet status`)."""
        rows = []
        for sid in self._known():
            sensor, entry = self.sensors.get(sid, {}), self.state.desired(sid)
            last = sensor.get("last_ack")
            if last is None and entry is not None and entry["result"] is not None:
                last = {"version": entry["version"], "result": entry["result"], "error": entry["error"]}
            rows.append({
                "sensor": sid, "online": bool(sensor) and self._online(sensor),
                "version": sensor.get("version"), "desired_version": entry["version"] if entry else None,
                "last_ack": last, "fps": sensor.get("fps"),
                "drops": (sensor["frames_dropped"] + sensor["sends_dropped"]) if "fps" in sensor else None,
                "temperatures_c": sensor.get("temperatures_c", {}), "uptime_s": sensor.get("uptime_s"),
                "provisioning": sensor.get("provisioning"),
                "received_fps": self._received_fps(sensor), "health_by": self._health_by(sensor),
                "received_version": self._received_version(sensor),
            })
        return {"sensors": rows, "backend": self.backend_state()}

    def _health_by(self, sensor: Dict[str, Any]) -> Optional[str]:
        """"receipt" when this sensor got a backend's receipt within receipts_timeout_s (its new configs are
        proved by what the backends took), "socket" when not (by what its own socket took), None when unseen."""
        if not sensor:
            return None
        now = time.monotonic()
        fresh = any(now - r["at"] < self.receipts_timeout_s for r in sensor.get("receipts", {}).values())
        return "receipt" if fresh else "socket"

    @staticmethod
    def _received_version(sensor: Dict[str, Any]) -> Optional[int]:
        """The config version of the frames the backends last took from this sensor (with several backends
        taking its frames, the oldest of them)."""
        versions = [r["version"] for r in sensor.get("receipts", {}).values() if r["frames"]]
        return min(versions) if versions else None


def _provisioning(hello: Any) -> Optional[Dict[str, Any]]:
    """The first-boot status a hello carries (state, step, error, fix, updated_ns), None when it has none."""
    if not hello.HasField("provisioning"):
        return None
    status = hello.provisioning
    return {"state": status.state, "step": status.step, "error": status.error, "fix": status.fix,
            "updated_ns": status.updated_ns or None}
