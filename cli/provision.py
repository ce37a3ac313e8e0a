"""Per-board provisioning: an inventory of boards becomes one bundle per board, applied at first boot.

A bundle is a folder the first-boot unit (``edgepose-firstboot.service``) applies once::

    bundle.yaml          what it is: sensor id, hostname, serial, backend host, file list
    sensor.yaml          the sensor config (endpoints pointing at the backend, camera size)
    camera.yaml          camera intrinsics: size, K, dist (OpenCV order)
    chrony-server.conf   the time server line: the backend host
    keys/ID.key, keys/ID.key_secret    the board's CURVE keypair (0644 / 0600)
    keys/backend.key, keys/fleet.key   the servers' public keys the board trusts

and ``allowlist/sensors/ID.key`` beside the bundles: each board's public key filed under its sensor id, for
the backend's ``allowed_keys_dir/sensors/`` and the fleet's ``STATE/allowed/sensors/``; and ``fleet/fleet.yaml`` (with
``fleet/backend.key``) for the fleet host: the backend whose receipts judge each new config's sender health.

The inventory (YAML)::

    backend: {host: 10.0.0.2, public_key: keys/backend.key}     # paths relative to the inventory
    fleet: {endpoint: tcp://10.0.0.2:5560, public_key: keys/fleet.key}   # endpoint optional
    defaults: {camera: {fps: 30}}          # optional: merged into every board's sensor.yaml
    boards:
      - sensor_id: cam1
        hostname: edgepose-cam1            # optional, default edgepose-<sensor_id>
        serial: 0a1b2c3d                   # optional
        camera: {size: [640, 480], K: [[500, 0, 319.5], [0, 500, 239.5], [0, 0, 1]], dist: [0, 0, 0, 0, 0]}
        # or: calibration: calib/cam1.yaml (a file with the same size/K/dist keys)
        backend: 10.0.0.3                  # optional: this board's backend host
"""

import copy
import functools
import os
import re
import shutil
import signal
from typing import Any, Dict, List, Optional

import yaml
from edgepose.proto import files, keys
from edgepose.proto import yaml_text as yaml_io
from edgepose.proto.config import ConfigError, parse_sensor_config
from edgepose.proto.topics import FEEDBACK_ENDPOINT, FLEET_ENDPOINT, FRAMES_ENDPOINT, SKELETONS_ENDPOINT, is_host

BUNDLE_FORMAT = 1
MODELS_DIR = "/etc/edgepose/models"  # where the Debian package puts the models (images/build_deb.py --models)
# What every board's sensor.yaml starts from (the packaged /etc/edgepose/sensor.yaml is this too): the
# Coral camera and the models `edgepose models fetch` writes, at their installed paths.
BOARD_DEFAULTS = {
    "version": 1,
    "sensor": {"id": "unprovisioned"},
    "camera": {"source": "/dev/video0", "width": 640, "height": 480, "fps": 30},
    "runtime": {"device": "auto"},
    "models": {role: {"spec": f"{MODELS_DIR}/{name}.spec.yaml", "cpu": f"{MODELS_DIR}/{name}.tflite",
                      "edgetpu": None}
               for role, name in (("detector", "pose_detection"), ("pose", "pose_landmark_full"))},
}
STATE_DIR = "var/lib/edgepose"
PROVISIONED_MARKER = STATE_DIR + "/provisioned.yaml"
CHRONY_TEMPLATE = "usr/share/edgepose/chrony-edgepose.conf"

_HOSTNAME = re.compile(r"^[a-z0-9]([a-z0-9-]{0,61}[a-z0-9])?$")
_ENDPOINT = re.compile(r"^tcp://(\[[0-9A-Fa-f:.]+\]|[^:/\[\]]+):\d+$")
_SENSOR_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,62}$")


class ProvisionError(ValueError):
    """The inventory or a bundle is invalid; the message names the board, the field and the fix."""


def _mapping(where: str, value: Any) -> Dict[str, Any]:
    if not isinstance(value, dict):
        raise ProvisionError(f"{where} must be a mapping, got {type(value).__name__} {value!r}")
    return value


def _host(where: str, value: Any) -> str:
    if not is_host(value):
        raise ProvisionError(f"{where} must be a host name or IP address (e.g. 10.0.0.2), got {value!r}")
    return value.strip("[]")


def _read_yaml(path: str, what: str) -> Any:
    try:
        with open(path, encoding="utf-8") as f:
            return yaml_io.load(f.read())
    except OSError as exc:
        raise ProvisionError(f"cannot read {what} {path}: {exc.strerror}") from None
    except (yaml.YAMLError, yaml_io.YamlLimitError, UnicodeDecodeError) as exc:
        raise ProvisionError(f"{what} {path} is not valid YAML{yaml_io.error_text(exc)}") from None


def _intrinsics(where: str, value: Any) -> Dict[str, Any]:
    """Validated {size: [w, h], K: 3x3, dist: 4/5/8/12/14 numbers} as plain lists."""
    cam = _mapping(where, value)
    missing = {"size", "K"} - set(cam)
    if missing:
        raise ProvisionError(f"{where} lacks {sorted(missing)}: give size [w, h], K (3x3) and dist")
    size = cam["size"]
    if (not isinstance(size, list) or len(size) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)):
        raise ProvisionError(f"{where}.size must be [width, height] in pixels, got {size!r}")
    K = cam["K"]
    if (not isinstance(K, list) or len(K) != 3
            or not all(isinstance(r, list) and len(r) == 3 and all(_number(v) for v in r) for r in K)):
        raise ProvisionError(f"{where}.K must be a 3x3 list of numbers, got {K!r}")
    if K[0][0] <= 0 or K[1][1] <= 0 or K[2] != [0, 0, 1] or K[1][0] != 0:
        raise ProvisionError(f"{where}.K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, "
                             f"got {K!r}")
    dist = cam.get("dist", [0.0] * 5)
    if not isinstance(dist, list) or len(dist) not in (4, 5, 8, 12, 14) or not all(_number(v) for v in dist):
        raise ProvisionError(f"{where}.dist must be 4, 5, 8, 12 or 14 numbers "
                             f"(OpenCV order k1 k2 p1 p2 k3 ...), got {dist!r}")
    return {"size": list(size), "K": [[float(v) for v in r] for r in K], "dist": [float(v) for v in dist]}


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and v == v and abs(v) != float("inf")


def _merge(base: Dict[str, Any], override: Dict[str, Any]) -> Dict[str, Any]:
    """Deep merge of two config mappings (override wins; nested mappings merge)."""
    out = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def load_inventory(path: str) -> Dict[str, Any]:
    """Read and validate an inventory file; relative file references become absolute."""
    here = os.path.dirname(os.path.abspath(path))
    doc = _mapping(f"inventory {path}", _read_yaml(path, "inventory"))
    unknown = set(doc) - {"backend", "fleet", "defaults", "boards"}
    if unknown:
        raise ProvisionError(f"inventory {path}: unknown keys {sorted(unknown)}; "
                             "allowed: backend, fleet, defaults, boards")
    backend = _mapping("inventory backend", doc.get("backend"))
    host = _host("inventory backend.host", backend.get("host"))
    fleet = _mapping("inventory fleet", doc.get("fleet", {}))
    servers = {}
    for name, section in (("backend", backend), ("fleet", fleet)):
        ref = section.get("public_key")
        if not isinstance(ref, str):
            raise ProvisionError(f"inventory {name}.public_key must name the {name}'s public key file; "
                                 f"create it with `edgepose keys generate {name} --dir keys`")
        key_path = os.path.join(here, ref)
        keys.load_public_key(key_path)
        servers[name] = key_path
    endpoint = fleet.get("endpoint", _connect(FLEET_ENDPOINT, host))
    if not isinstance(endpoint, str) or not _ENDPOINT.match(endpoint):
        raise ProvisionError(f"inventory fleet.endpoint must look like tcp://HOST:PORT, got {endpoint!r}")
    defaults = _mapping("inventory defaults", doc.get("defaults", {}))
    boards = doc.get("boards")
    if not isinstance(boards, list) or not boards:
        raise ProvisionError(f"inventory {path}: boards must be a non-empty list of boards")
    seen: Dict[str, str] = {}
    out = []
    for index, raw in enumerate(boards):
        board = _board(f"inventory boards[{index}]", raw, here, host)
        for field in ("sensor_id", "hostname"):
            other = seen.get(field + "=" + board[field])
            if other is not None:
                raise ProvisionError(f"inventory boards[{index}]: {field} {board[field]!r} is already "
                                     f"used by {other}; each board needs its own")
            seen[field + "=" + board[field]] = f"boards[{index}]"
        out.append(board)
    return {"backend_host": host, "fleet_endpoint": endpoint, "server_keys": servers, "defaults": defaults,
            "boards": out}


def _board(where: str, raw: Any, here: str, backend_host: str) -> Dict[str, Any]:
    board = _mapping(where, raw)
    unknown = set(board) - {"sensor_id", "hostname", "serial", "camera", "calibration", "backend"}
    if unknown:
        raise ProvisionError(f"{where}: unknown keys {sorted(unknown)}; allowed: sensor_id, hostname, "
                             "serial, camera, calibration, backend")
    sid = board.get("sensor_id")
    if not isinstance(sid, str) or not _SENSOR_ID.match(sid):
        raise ProvisionError(f"{where}.sensor_id must be 1-63 letters, digits, '.', '_' or '-' "
                             f"(e.g. cam1), got {sid!r}")
    where = f"{where} ({sid})"
    hostname = board.get("hostname", "edgepose-" + sid.lower().replace("_", "-").replace(".", "-"))
    if not isinstance(hostname, str) or not _HOSTNAME.match(hostname):
        raise ProvisionError(f"{where}.hostname must be a lower-case host name label (a-z, 0-9, '-'), "
                             f"got {hostname!r}")
    serial = board.get("serial")
    if serial is not None and (not isinstance(serial, (str, int)) or not str(serial).isalnum()):
        raise ProvisionError(f"{where}.serial must be the board's serial number (letters and digits), "
                             f"got {serial!r}")
    if ("camera" in board) == ("calibration" in board):
        raise ProvisionError(f"{where}: give exactly one of camera (size, K, dist) or calibration (a file)")
    if "calibration" in board:
        ref = board["calibration"]
        if not isinstance(ref, str):
            raise ProvisionError(f"{where}.calibration must be a file path, got {ref!r}")
        calib_path = os.path.join(here, ref)
        intrinsics = _intrinsics(f"{where} calibration {calib_path}", _read_yaml(calib_path, "calibration"))
    else:
        intrinsics = _intrinsics(f"{where}.camera", board["camera"])
    host = _host(f"{where}.backend", board.get("backend", backend_host))
    return {"sensor_id": sid, "hostname": hostname, "serial": None if serial is None else str(serial),
            "intrinsics": intrinsics, "backend_host": host}


def _connect(bind_endpoint: str, host: str) -> str:
    """The endpoint a sensor connects to for a server that binds ``tcp://*:PORT``."""
    return bind_endpoint.replace("*", f"[{host}]" if ":" in host else host, 1)


def sensor_config(board: Dict[str, Any], defaults: Dict[str, Any],
                  fleet_endpoint: Optional[str] = None) -> Dict[str, Any]:
    """The board's sensor.yaml: the board defaults, the inventory's defaults, then what is this board's own
    (endpoints, and CURVE with the keys where `apply_bundle` puts them)."""
    width, height = board["intrinsics"]["size"]
    host = board["backend_host"]
    key_dir = "/" + STATE_DIR + "/keys/"
    own = {
        "version": 1,
        "sensor": {"id": board["sensor_id"]},
        "camera": {"width": width, "height": height},
        "sender": {"endpoint": _connect(FRAMES_ENDPOINT, host)},
        "feedback": {"endpoint": _connect(FEEDBACK_ENDPOINT, host)},
        "security": {"mode": "curve", "secret_key": key_dir + board["sensor_id"] + keys.SECRET_SUFFIX,
                     "backend_public_key": key_dir + "backend" + keys.PUBLIC_SUFFIX,
                     "fleet_public_key": key_dir + "fleet" + keys.PUBLIC_SUFFIX},
        "fleet": {"endpoint": fleet_endpoint},
    }
    return _merge(_merge(BOARD_DEFAULTS, defaults), own)


def _write(path: str, text: str, mode: int = 0o644) -> None:
    """Write atomically (temp file in the same folder, fsync, rename) with the final mode from the start;
    the temp file of a write a kill cut short goes first."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    files.remove_stale_temps(path)
    files.write_atomic(path, text.encode("utf-8"), mode)


def yaml_text(doc: Any) -> str:
    return yaml_io.dump(doc, default_flow_style=False)


def write_bundles(inventory: Dict[str, Any], out_dir: str) -> List[str]:
    """One bundle folder per board under ``out_dir``, plus ``allowlist/sensors/ID.key`` with every board's
    public key filed under its sensor id (the binding the backend and fleet check: that key speaks for ID only).

    A board's existing keypair is kept (re-running after an inventory change does not rotate keys).
    Returns the bundle folders.
    """
    configs = {}  # every board's config is checked before anything is written
    for board in inventory["boards"]:
        text = yaml_text(sensor_config(board, inventory["defaults"], inventory["fleet_endpoint"]))
        _check_sensor_config(text, f"inventory board {board['sensor_id']}: sensor.yaml (defaults + board)")
        configs[board["sensor_id"]] = text
    allow = os.path.join(out_dir, "allowlist", "sensors")
    os.makedirs(allow, exist_ok=True)
    written = []
    for board in inventory["boards"]:
        sid = board["sensor_id"]
        bundle = os.path.join(out_dir, sid)
        key_dir = os.path.join(bundle, "keys")
        os.makedirs(key_dir, mode=0o700, exist_ok=True)
        os.chmod(bundle, 0o700)
        os.chmod(key_dir, 0o700)
        public, secret = keys.key_paths(key_dir, sid)
        if not (os.path.exists(public) and os.path.exists(secret)):
            keys.generate_keypair(sid, key_dir)
        keys.load_secret_key(secret)
        for name, src in inventory["server_keys"].items():
            _write(os.path.join(key_dir, name + keys.PUBLIC_SUFFIX), _read_text(src))
        _write(os.path.join(allow, sid + keys.PUBLIC_SUFFIX), _read_text(public))
        _write(os.path.join(bundle, "sensor.yaml"), configs[sid], 0o640)
        _write(os.path.join(bundle, "camera.yaml"), yaml_text(board["intrinsics"]))
        _write(os.path.join(bundle, "chrony-server.conf"), chrony_server_line(board["backend_host"]))
        manifest = {"format": BUNDLE_FORMAT, "sensor_id": sid, "hostname": board["hostname"],
                    "serial": board["serial"], "backend_host": board["backend_host"],
                    "fleet_endpoint": inventory["fleet_endpoint"]}
        _write(os.path.join(bundle, "bundle.yaml"), yaml_text(manifest))
        written.append(bundle)
    _write_fleet_config(inventory, os.path.join(out_dir, "fleet"))
    return written


FLEET_STATE_KEYS = "/var/lib/edgepose-fleet/keys"  # edgepose-fleet.service's StateDirectory, keys/


def _write_fleet_config(inventory: Dict[str, Any], folder: str) -> None:
    """The fleet host's fleet.yaml (/etc/edgepose/fleet.yaml): receipts from the site's backend, its public key
    beside it (for STATE/keys/backend.key)."""
    from edgepose.fleet.config import fleet_config_text  # the fleet host's package, not the board's

    endpoint = _connect(SKELETONS_ENDPOINT, inventory["backend_host"])
    _write(os.path.join(folder, "fleet.yaml"),
           fleet_config_text(endpoint, FLEET_STATE_KEYS + "/backend" + keys.PUBLIC_SUFFIX))
    _write(os.path.join(folder, "backend" + keys.PUBLIC_SUFFIX), _read_text(inventory["server_keys"]["backend"]))


def chrony_server_line(host: str) -> str:
    """The board's one time source: the backend host, polled every 16-64 s (LAN), fast first sync."""
    return f"server {host} iburst minpoll 4 maxpoll 6 prefer\n"


def _check_sensor_config(text: str, source: str) -> None:
    """The same schema check `edgepose config check` and the sensor apply."""
    try:
        parse_sensor_config(text, source)
    except ConfigError as exc:
        raise ProvisionError(str(exc)) from None


def _read_text(path: str) -> str:
    with open(path) as f:
        return f.read()


def load_bundle(bundle: str) -> Dict[str, Any]:
    """The validated manifest of a bundle folder (every file it needs is there, the secret key is 0600)."""
    path = os.path.join(bundle, "bundle.yaml")
    manifest = _mapping(f"bundle manifest {path}", _read_yaml(path, "bundle manifest"))
    if manifest.get("format") != BUNDLE_FORMAT:
        raise ProvisionError(f"bundle {bundle}: format {manifest.get('format')!r} is not {BUNDLE_FORMAT}; "
                             "re-create it with this version's `edgepose provision`")
    sid = manifest.get("sensor_id")
    if not isinstance(sid, str) or not _SENSOR_ID.match(sid):
        raise ProvisionError(f"bundle {bundle}: sensor_id {sid!r} is invalid")
    hostname = manifest.get("hostname")
    if not isinstance(hostname, str) or not _HOSTNAME.match(hostname):
        raise ProvisionError(f"bundle {bundle}: hostname {hostname!r} is invalid")
    for name in ("sensor.yaml", "camera.yaml", "chrony-server.conf", f"keys/{sid}.key", "keys/backend.key",
                 "keys/fleet.key"):
        if not os.path.isfile(os.path.join(bundle, name)):
            raise ProvisionError(f"bundle {bundle} lacks {name}: re-create it with `edgepose provision`")
    keys.load_secret_key(os.path.join(bundle, "keys", sid + keys.SECRET_SUFFIX))
    _check_sensor_config(_read_text(os.path.join(bundle, "sensor.yaml")), f"bundle {bundle} sensor.yaml")
    camera = os.path.join(bundle, "camera.yaml")
    _intrinsics(f"bundle camera file {camera}", _read_yaml(camera, "camera file"))
    return manifest


STATUS_FILE = STATE_DIR + "/provisioning.yaml"
# The steps of applying a bundle, in order. Each one rewrites its files whole (atomically), so rerunning
# it after a kill or a failure gives the same result; the marker comes last, after the bundle is gone.
APPLY_STEPS = ("check", "keys", "config", "time", "hostname", "remove", "marker")
# Test hook (not for production): SIGKILL the process right after the named step (or "remove:renamed",
# between renaming the bundle away and deleting it), so a test can kill an apply at each step.
KILL_AFTER_ENV = "EDGEPOSE_PROVISION_KILL_AFTER"
KILL_POINTS = APPLY_STEPS[:5] + ("remove:renamed",) + APPLY_STEPS[5:]
REMOVING_SUFFIX = ".removing"
_RETRY = "then reboot, or `systemctl restart edgepose-firstboot`, to retry: every step reruns safely"
STEP_FIXES = {
    "check": "put this board's bundle (from `edgepose provision --inventory ... --out ...`) in place, " + _RETRY,
    "remove": "make the bundle's folder writable (is /boot mounted read-write?), " + _RETRY,
}
STEP_FIX_DEFAULT = "make sure the root file system is mounted read-write and has free space, " + _RETRY


class ApplyError(ProvisionError):
    """A first-boot step failed; carries the step and the fix (also in the status file)."""

    def __init__(self, step: str, error: str) -> None:
        self.step, self.error = step, error
        self.fix = STEP_FIXES.get(step, STEP_FIX_DEFAULT)
        super().__init__(f"provisioning failed at step {step}: {error}; fix: {self.fix}")


def read_status(root: str = "/") -> Optional[Dict[str, Any]]:
    """The first-boot status file (state running/failed/done, step, error, fix) and when it was last written
    (updated_ns), None when absent or unreadable (a status must never stop the sensor). The sensor's config
    agent reports it in its hello."""
    doc = _status_file(root)
    try:
        written_ns = os.stat(os.path.join(root, STATUS_FILE)).st_mtime_ns  # when its last step wrote it
    except OSError:
        return None
    return None if doc is None else dict(doc, updated_ns=written_ns)


def _status_file(root: str) -> Optional[Dict[str, Any]]:
    """The status file's mapping as written, None when absent or unreadable."""
    try:
        doc = _read_yaml(os.path.join(root, STATUS_FILE), "provisioning status")
    except ProvisionError:
        return None
    return doc if isinstance(doc, dict) else None


def _kill_point(name: str) -> None:
    if os.environ.get(KILL_AFTER_ENV) == name:
        os.kill(os.getpid(), signal.SIGKILL)


def apply_first(candidates: List[str], root: str = "/", board_serial: Optional[str] = None,
                remove: bool = False) -> Optional[Dict[str, Any]]:
    """First boot: apply the first bundle found among ``candidates``; finish an apply a kill interrupted.

    Returns the manifest applied (or finished), None when there is nothing to do.
    """
    for folder in candidates:  # a kill during removal left the renamed bundle: finish deleting it
        leftover = os.path.normpath(folder) + REMOVING_SUFFIX
        if os.path.isdir(leftover):
            _Transaction(root, _status_file(root) or {"done": []}).run(
                [("remove", functools.partial(shutil.rmtree, leftover))])
    bundle = find_bundle(candidates)
    if bundle is not None:
        return apply_bundle(bundle, root=root, board_serial=board_serial, remove=remove)
    status = _status_file(root)
    marker = os.path.join(root, PROVISIONED_MARKER)
    removed = status is not None and "hostname" in status.get("done", []) and status.get("step") in (
        "remove", "marker")
    if removed and not os.path.isfile(marker):
        manifest = _mapping("provisioning status manifest", status.get("manifest"))
        _Transaction(root, status).run([("marker", lambda: _write_marker(root, manifest))])
        return manifest
    return None


def apply_bundle(bundle: str, root: str = "/", board_serial: Optional[str] = None,
                 remove: bool = False) -> Dict[str, Any]:
    """Install a bundle into the system at ``root``: keys, config, intrinsics, time server, hostname; with
    ``remove`` delete the bundle (its secret key) before writing the marker.

    Runs the `APPLY_STEPS`, recording each in the status file (`read_status`); a failing step raises
    `ApplyError` naming the step and the fix. When both the bundle and ``board_serial`` name a serial they
    must match (the wrong board's bundle would clone another sensor's identity). Ownership is left to the
    caller (the first-boot unit chowns /var/lib/edgepose to the service user).
    """
    manifest: Dict[str, Any] = {}
    status: Dict[str, Any] = {"bundle": bundle, "done": []}
    transaction = _Transaction(root, status)

    def check() -> None:
        manifest.update(load_bundle(bundle))
        if manifest.get("serial") and board_serial and str(manifest["serial"]) != board_serial:
            raise ProvisionError(f"bundle {bundle} is for board serial {manifest['serial']} "
                                 f"({manifest['sensor_id']}) but this board is {board_serial}: put this "
                                 "board's bundle in place")
        status.update(sensor_id=manifest["sensor_id"], manifest=dict(manifest))

    steps = [("check", check), ("keys", lambda: _install_keys(bundle, root)),
             ("config", lambda: _install_config(bundle, root)), ("time", lambda: _install_time(bundle, root)),
             ("hostname", lambda: _install_hostname(root, manifest["hostname"]))]
    if remove:
        steps.append(("remove", lambda: _remove_bundle(bundle)))
    steps.append(("marker", lambda: _write_marker(root, manifest)))
    transaction.run(steps)
    return manifest


class _Transaction:
    """Runs named steps, writing the status file before and after each (what is done, what failed)."""

    def __init__(self, root: str, status: Dict[str, Any]) -> None:
        self.path = os.path.join(root, STATUS_FILE)
        self.status = status

    def _save(self, **fields: Any) -> None:
        self.status.update(fields)
        _write(self.path, yaml_text(self.status))

    def run(self, steps: List[Any]) -> None:
        for name, action in steps:
            self._save(state="running", step=name, error=None, fix=None)
            try:
                action()
            except (ValueError, OSError) as exc:  # ProvisionError, KeyFileError, ConfigError
                failure = ApplyError(name, str(exc))
                self._save(state="failed", error=failure.error, fix=failure.fix)
                raise failure from None
            self.status["done"] = [s for s in self.status["done"] if s != name] + [name]
            self._save(state="done" if name == "marker" else "running")
            _kill_point(name)


def _install_keys(bundle: str, root: str) -> None:
    key_dir = os.path.join(root, STATE_DIR, "keys")
    os.makedirs(key_dir, mode=0o700, exist_ok=True)
    os.chmod(key_dir, 0o700)
    for name in sorted(os.listdir(os.path.join(bundle, "keys"))):
        mode = keys.SECRET_MODE if name.endswith(keys.SECRET_SUFFIX) else keys.PUBLIC_MODE
        _write(os.path.join(key_dir, name), _read_text(os.path.join(bundle, "keys", name)), mode)


def _install_config(bundle: str, root: str) -> None:
    state = os.path.join(root, STATE_DIR)
    _write(os.path.join(state, "sensor.yaml"), _read_text(os.path.join(bundle, "sensor.yaml")), 0o640)
    _write(os.path.join(state, "camera.yaml"), _read_text(os.path.join(bundle, "camera.yaml")))


def _install_time(bundle: str, root: str) -> None:
    _write(os.path.join(root, "etc/edgepose/chrony-server.conf"),
           _read_text(os.path.join(bundle, "chrony-server.conf")))
    template = os.path.join(root, CHRONY_TEMPLATE)
    chrony_dir = os.path.join(root, "etc/chrony")
    if os.path.isfile(template) and os.path.isdir(chrony_dir):
        original = os.path.join(chrony_dir, "chrony.conf")
        if os.path.isfile(original) and not os.path.exists(original + ".orig"):
            _write(original + ".orig", _read_text(original))
        _write(original, _read_text(template))


def _install_hostname(root: str, hostname: str) -> None:
    _write(os.path.join(root, "etc/hostname"), hostname + "\n")
    _set_hosts_entry(os.path.join(root, "etc/hosts"), hostname)


def _remove_bundle(bundle: str) -> None:
    """Rename the bundle away in one step (no half-deleted bundle is ever found again), then delete it;
    `apply_first` finishes a deletion a kill interrupted."""
    renamed = os.path.normpath(bundle) + REMOVING_SUFFIX
    if os.path.isdir(renamed):
        shutil.rmtree(renamed)
    os.rename(bundle, renamed)
    _kill_point("remove:renamed")
    shutil.rmtree(renamed)


def _write_marker(root: str, manifest: Dict[str, Any]) -> None:
    _write(os.path.join(root, PROVISIONED_MARKER), yaml_text(manifest))


def _set_hosts_entry(path: str, hostname: str) -> None:
    """Point 127.0.1.1 at the new hostname (Debian's convention), keeping every other line."""
    lines = _read_text(path).splitlines() if os.path.isfile(path) else ["127.0.0.1\tlocalhost"]
    lines = [line for line in lines if not line.startswith("127.0.1.1")]
    lines.append(f"127.0.1.1\t{hostname}")
    _write(path, "\n".join(lines) + "\n")


def find_bundle(candidates: List[str]) -> Optional[str]:
    """The first candidate folder that holds a bundle manifest."""
    for folder in candidates:
        if os.path.isfile(os.path.join(folder, "bundle.yaml")):
            return folder
    return None


# --- allow-lists: the key-to-role/id binding (a NAME.key file under ALLOWED/ROLE/) ------------------------

def _role(role: str) -> str:
    if role not in keys.ROLE_FOLDERS:
        raise ProvisionError(f"role {role!r}: expected {', '.join(keys.ROLE_FOLDERS[:-1])} or "
                             f"{keys.ROLE_FOLDERS[-1]}")
    return role


def _filed(folder: str, public: bytes) -> Optional[str]:
    """The name under which `public` is filed in `folder`, or None."""
    for entry in sorted(os.listdir(folder)) if os.path.isdir(folder) else []:
        if entry.endswith(keys.PUBLIC_SUFFIX):
            try:
                if keys.load_public_key(os.path.join(folder, entry)) == public:
                    return entry[:-len(keys.PUBLIC_SUFFIX)]
            except keys.KeyFileError:
                continue
    return None


def allow_key(allowed_dir: str, role: str, name: str, public_path: str) -> str:
    """File the public key of `public_path` as ALLOWED/ROLE/NAME.key (the key then speaks as NAME in that role;
    servers pick it up while running). Refuses a name taken or a key filed under another name in that role."""
    folder = os.path.join(allowed_dir, _role(role))
    target = keys.key_paths(folder, name)[0]
    public = keys.load_public_key(public_path)
    other = _filed(folder, public)
    if other is not None:
        raise ProvisionError(f"that key is already filed as {role}/{other}: one key speaks for one {role[:-1]}; "
                             f"revoke it first (`edgepose keys revoke {role} {other} --dir {allowed_dir}`)")
    if os.path.lexists(target):
        raise ProvisionError(f"{target} exists: {role[:-1]} {name} has a key; revoke it first to replace it")
    # The folders its server needs: the backend's two, or the fleet's (sensors and admins) for an operator.
    for each in (("sensors",) if role == "admins" else keys.BACKEND_ROLE_FOLDERS) + (role,):
        os.makedirs(os.path.join(allowed_dir, each), exist_ok=True)
    _write(target, _read_text(public_path), keys.PUBLIC_MODE)
    return target


def revoke_key(allowed_dir: str, role: str, name: str) -> str:
    """Remove ALLOWED/ROLE/NAME.key; running servers refuse the key from their next re-read on and close its
    connections."""
    target = keys.key_paths(os.path.join(allowed_dir, _role(role)), name)[0]
    try:
        os.remove(target)
    except FileNotFoundError:
        raise ProvisionError(f"no key {target} to revoke") from None
    return target


def migrate_allow_list(allowed_dir: str, consumers: List[str], old_admins: Optional[str] = None
                       ) -> Dict[str, List[str]]:
    """Move the key files of an allow-list of before roles into its role folders: those directly in
    `allowed_dir` into sensors/ (`consumers`, by name, into consumers/); with `old_admins` (the fleet's operators'
    folder of before) its keys into admins/, and the emptied folder goes. Returns {role: names moved}."""
    sources = {"sensors": allowed_dir, "consumers": allowed_dir, "admins": old_admins}
    flat = _key_names(allowed_dir)
    unknown = sorted(set(consumers) - set(flat))
    if unknown:
        raise ProvisionError(f"--consumer {', '.join(unknown)}: no such key file in {allowed_dir} "
                             f"(it holds {', '.join(flat) or 'none'})")
    plan = [("consumers" if name in consumers else "sensors", name) for name in flat]
    plan += [("admins", name) for name in (_key_names(old_admins) if old_admins else [])]
    # The backend's role folders (sensors, consumers), or the fleet's (sensors, admins) when its operators move.
    roles = ["sensors"] + (["consumers"] if consumers or not old_admins else []) + (["admins"] if old_admins else [])
    for role, name in plan:
        target = os.path.join(allowed_dir, role, name + keys.PUBLIC_SUFFIX)
        if os.path.lexists(target):
            raise ProvisionError(f"cannot move {os.path.join(sources[role], name + keys.PUBLIC_SUFFIX)}: {target} "
                                 "exists already; remove one of them")
    moved: Dict[str, List[str]] = {role: [] for role in roles}
    for role in roles:
        os.makedirs(os.path.join(allowed_dir, role), exist_ok=True)
    for role, name in plan:
        os.rename(os.path.join(sources[role], name + keys.PUBLIC_SUFFIX),
                  os.path.join(allowed_dir, role, name + keys.PUBLIC_SUFFIX))
        moved[role].append(name)
    if old_admins and not os.listdir(old_admins):
        os.rmdir(old_admins)
    return moved


def _key_names(folder: str) -> List[str]:
    """The NAME of each NAME.key directly in `folder`; ProvisionError when it is no folder."""
    if not os.path.isdir(folder):
        raise ProvisionError(f"{folder} is not a folder: give the allow-list folder of before")
    return sorted(n[:-len(keys.PUBLIC_SUFFIX)] for n in os.listdir(folder) if n.endswith(keys.PUBLIC_SUFFIX))
