"""The files of a zone split: one backend config (and subset calibration) per zone, the merger's config and a
manifest, so that `edgepose backend run --config OUT/zone1/backend.yaml` and `edgepose zones merge --config
OUT/merger.yaml` run them as they are.

    OUT/zones.yaml            the split: each zone's cameras (own and shared), its endpoints and config
    OUT/zone<k>/calibration.toml   the zone's cameras (own and shared border cameras)
    OUT/zone<k>/backend.yaml  the base config with the zone's calibration and ports
    OUT/merger.yaml           the merger: every zone's skeletons endpoint, its own endpoint and security
    OUT/sensors.yaml          per camera, the sensor config's `sender.endpoints` and `feedback.endpoints`: its
                              zones' backends (two or more for a border camera, which feeds each zone)

Ports: zone k (from 1) binds frames / feedback / skeletons on base_port + 10 (k - 1) + 0 / 1 / 2; the merger
publishes on `merger_port` (by default the backend's usual 5557, so consumers need not know about zones).
"""
import copy
import os
from typing import Any, Dict, List, Optional, Sequence

from edgepose.proto import keys, yaml_text
from edgepose.proto.calibration import save_calibration
from edgepose.proto.camera import Camera
from edgepose.proto.topics import is_host

from .zones import Zone

PORTS_PER_ZONE = 10


def zone_name(index: int) -> str:
    return f"zone{index + 1}"


def zone_endpoints(index: int, base_port: int) -> Dict[str, str]:
    """The bind endpoints of zone `index` (from 0)."""
    port = base_port + PORTS_PER_ZONE * index
    return {"frames": f"tcp://*:{port}", "feedback": f"tcp://*:{port + 1}", "skeletons": f"tcp://*:{port + 2}"}


def _public_key(secret_key: Optional[str]) -> Optional[str]:
    """The NAME.key beside a NAME.key_secret (the zone backends' public key the merger checks them with)."""
    if not secret_key or not secret_key.endswith(keys.SECRET_SUFFIX):
        return None
    return secret_key[:-len(keys.SECRET_SUFFIX)] + keys.PUBLIC_SUFFIX


def sensor_endpoints(cameras: Sequence[Camera], zones: Sequence[Zone],
                     written: Sequence[Dict[str, Any]]) -> Dict[str, Dict[str, Any]]:
    """By camera name: the sensor config keys `sender.endpoints` and `feedback.endpoints` that reach every
    zone backend holding the camera (`written`: the manifest's zones, with their host and bind endpoints)."""
    out: Dict[str, Dict[str, Any]] = {}
    for index, camera in enumerate(cameras):
        holders = [entry for zone, entry in zip(zones, written) if index in zone.cameras]
        out[camera.name] = {role: {"endpoints": [entry["endpoints"][kind].replace("*", entry["host"])
                                                  for entry in holders]}
                            for role, kind in (("sender", "frames"), ("feedback", "feedback"))}
    return out


def write_split(out: str, cameras: Sequence[Camera], zones: Sequence[Zone], base: Dict[str, Any],
                effective: Dict[str, Any], *, base_port: int, merger_port: int, hosts: Sequence[str],
                severed_pairs: int) -> Dict[str, Any]:
    """Write the split's files into `out` (created; must not hold a split); returns the manifest.

    `base` is the base backend YAML as written (kept as is but for calibration, endpoints and output, which
    are per zone: output files are left out so zones cannot overwrite each other's), `effective` its effective
    config (for the security mode and keys). `hosts`: one host per zone, or one for all."""
    if os.path.exists(os.path.join(out, "zones.yaml")):
        raise ValueError(f"--out {out}: already holds a split (zones.yaml): remove it or choose another folder")
    if len(hosts) not in (1, len(zones)):
        raise ValueError(f"--hosts: {len(hosts)} hosts for {len(zones)} zones; give one for all or one per zone")
    bad = [host for host in hosts if not is_host(host)]
    if bad:
        raise ValueError(f"--hosts {bad[0]!r}: give host names or IP addresses (e.g. 10.0.0.2), comma-separated")
    ports = [base_port + PORTS_PER_ZONE * i + j for i in range(len(zones)) for j in range(3)]
    if base_port < 1024 or ports[-1] > 65535 or merger_port in ports or not 1024 <= merger_port <= 65535:
        raise ValueError(f"ports {ports[0]}-{ports[-1]} (--base-port {base_port}) and --merger-port {merger_port}: "
                         "must be 1024-65535 and the merger's apart from the zones'")
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as exc:   # a file there, or a file on the way to it
        raise ValueError(f"--out {out}: cannot make the folder ({exc.strerror}); pick another folder") from None
    curve = effective["security"]["mode"] == "curve"
    manifest: Dict[str, Any] = {"cameras": len(cameras), "severed_overlap_pairs": severed_pairs, "zones": []}
    merger_zones: List[Dict[str, Any]] = []
    for index, zone in enumerate(zones):
        name = zone_name(index)
        folder = os.path.join(out, name)
        os.makedirs(folder, exist_ok=True)
        save_calibration(os.path.join(folder, "calibration.toml"), [cameras[c] for c in zone.cameras])
        config = {"calibration": "calibration.toml", "endpoints": zone_endpoints(index, base_port)}
        config.update((key, copy.deepcopy(value)) for key, value in base.items()
                      if key not in ("calibration", "endpoints", "output"))
        with open(os.path.join(folder, "backend.yaml"), "w") as handle:
            handle.write(f"# {name} of the zone split: `edgepose backend run --config {name}/backend.yaml`\n")
            yaml_text.dump(config, handle, default_flow_style=False)
        host = hosts[index if len(hosts) > 1 else 0]
        skeletons = config["endpoints"]["skeletons"].replace("*", host)
        merger_zones.append({"name": name, "skeletons": skeletons})
        if curve:
            merger_zones[-1]["server_key"] = _public_key(effective["security"]["secret_key"])
        manifest["zones"].append({
            "name": name, "config": f"{name}/backend.yaml", "host": host, "endpoints": config["endpoints"],
            "cameras": [cameras[c].name for c in zone.cameras],
            "own": [cameras[c].name for c in zone.core],
            "shared": {cameras[c].name: zone_name(owner) for c, owner in sorted(zone.shared.items())}})
    merger: Dict[str, Any] = {"zones": merger_zones, "endpoints": {"skeletons": f"tcp://*:{merger_port}"},
                              "security": {"mode": effective["security"]["mode"]}}
    if curve:
        merger["security"]["allowed_keys_dir"] = effective["security"]["allowed_keys_dir"]
    with open(os.path.join(out, "merger.yaml"), "w") as handle:
        handle.write("# The zones' merger: `edgepose zones merge --config merger.yaml`\n")
        yaml_text.dump(merger, handle, default_flow_style=False)
    manifest["merger"] = "merger.yaml"
    manifest["sensors"] = "sensors.yaml"
    with open(os.path.join(out, "sensors.yaml"), "w") as handle:
        handle.write("# Each camera's sensor-side endpoints: put a camera's `sender` and `feedback` keys into its "
                     "sensor config\n# (a border camera sends every frame to each zone's backend; block style: the "
                     "board's PyYAML 3.13 reads no tcp://host:port unquoted inside [...]).\n")
        yaml_text.dump(sensor_endpoints(cameras, zones, manifest["zones"]), handle, default_flow_style=False)
    with open(os.path.join(out, "zones.yaml"), "w") as handle:
        yaml_text.dump(manifest, handle, default_flow_style=False)
    return manifest
