"""The zone split on a simulated site's calibration (the corridor rig, written to TOML and read back): every
camera in exactly one zone, each zone connected, border cameras shared both ways between neighbours, the same
split on every run; `edgepose zones split` writing configs the backend and the merger load as they are; and
`edgepose zones play` sending each camera to the zones that hold it, over real sockets."""
import json
import subprocess
import sys

import numpy as np
import pytest
import zmq
from edgepose.backend.merger_config import load_merger_config
from edgepose.backend.overlap import camera_overlap
from edgepose.backend.zones import split_zones
from edgepose.proto.calibration import load_calibration, save_calibration
from edgepose.proto.camera import CameraRig
from edgepose.proto.config import load_backend_config
from edgepose.proto.wire import decode_frame2d
from edgepose.sim.rigs import make_rig
from helpers_devapp import free_port
from scipy.sparse.csgraph import connected_components

DEPTH = (0.3, 30.0)


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """The corridor's calibration as a user has it (a TOML file) and the volume persons can be in."""
    rig = make_rig("corridor")
    path = str(tmp_path_factory.mktemp("site") / "calibration.toml")
    save_calibration(path, list(rig.cameras))
    x0, y0, x1, y1 = rig.area
    return path, CameraRig(load_calibration(path)), [x0 - 0.8, y0 - 0.8, 0.0, x1 + 0.8, y1 + 0.8, 2.2]


@pytest.mark.parametrize("count", [2, 3, 4])
def test_every_camera_is_in_one_connected_zone_and_neighbours_share_border_cameras(site, count):
    _, rig, volume = site
    zones = split_zones(rig, count, min_depth_m=DEPTH[0], max_depth_m=DEPTH[1], volume_m=volume, min_shared=2)
    overlap = camera_overlap(rig, *DEPTH, volume)
    owners = [z for z, zone in enumerate(zones) for _ in zone.core]
    assert sorted(c for zone in zones for c in zone.core) == list(range(len(rig)))
    assert len(owners) == len(rig)
    for z, zone in enumerate(zones):
        core = np.array(zone.core)
        parts, _ = connected_components(overlap[np.ix_(core, core)], directed=False)
        assert parts == 1, f"zone {z} of {count}: its cameras fall apart into {parts} groups"
        for camera, owner in zone.shared.items():
            assert owner != z and camera in zones[owner].core
    for a in range(count):
        for b in range(count):
            neighbours = overlap[np.ix_(zones[a].core, zones[b].core)].any()
            if a != b and neighbours:
                from_b = [c for c, owner in zones[a].shared.items() if owner == b]
                assert len(from_b) >= 2, f"zones {a} and {b} overlap but {a} shares {from_b} of {b}"


def test_the_split_is_the_same_on_every_run_and_balanced_by_default(site):
    _, rig, volume = site
    runs = [split_zones(rig, 3, min_depth_m=DEPTH[0], max_depth_m=DEPTH[1], volume_m=volume) for _ in range(2)]
    assert runs[0] == runs[1]
    sizes = [len(zone.core) for zone in runs[0]]
    assert max(sizes) - min(sizes) <= 1, sizes


def test_zones_follow_the_corridor(site):
    """On a long site the zones are consecutive stretches of it: their cameras' mean positions along the
    corridor are ordered and their ranges do not interleave much."""
    _, rig, volume = site
    zones = split_zones(rig, 3, min_depth_m=DEPTH[0], max_depth_m=DEPTH[1], volume_m=volume)
    along = np.array([(-c.R.T @ c.t)[0] for c in rig])
    centres = [along[list(zone.core)].mean() for zone in zones]
    assert centres == sorted(centres)
    for left, right in zip(zones, zones[1:]):
        assert np.median(along[list(left.core)]) < np.min(along[list(right.core)]) + 4.0


def test_split_command_writes_configs_the_backend_and_the_merger_load(site, tmp_path):
    path, rig, volume = site
    (tmp_path / "base.yaml").write_text(f"association: {{volume_m: {volume}}}\nsecurity: {{mode: plain}}\n"
                                        "tracking: {min_hits: 2}\n")
    out = tmp_path / "split"
    run = subprocess.run([sys.executable, "-m", "edgepose.cli", "zones", "split", "--calibration", path,
                          "--zones", "3", "--config", str(tmp_path / "base.yaml"), "--out", str(out),
                          "--base-port", "6100", "--json"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    manifest = json.loads(run.stdout)
    assert [z["name"] for z in manifest["zones"]] == ["zone1", "zone2", "zone3"]
    ports = set()
    for zone in manifest["zones"]:
        config = load_backend_config(str(out / zone["config"]))
        assert config["tracking"]["min_hits"] == 2 and config["association"]["volume_m"] == volume
        assert [c.name for c in load_calibration(config["calibration"])] == zone["cameras"]
        assert set(zone["own"]) | set(zone["shared"]) == set(zone["cameras"])
        ports |= {int(e.rsplit(":", 1)[1]) for e in config["endpoints"].values()}
    assert len(ports) == 9 and min(ports) == 6100
    merger = load_merger_config(str(out / "merger.yaml"))
    assert [int(z["skeletons"].rsplit(":", 1)[1]) for z in merger["zones"]] == [6102, 6112, 6122]
    assert sorted(c for z in manifest["zones"] for c in z["own"]) == sorted(c.name for c in rig)
    again = subprocess.run([sys.executable, "-m", "edgepose.cli", "zones", "split", "--calibration", path,
                            "--zones", "3", "--out", str(out)], capture_output=True, text=True)
    assert again.returncode == 2 and "already holds a split" in again.stderr


def test_split_refuses_more_zones_than_cameras(site, tmp_path):
    path, rig, _ = site
    run = subprocess.run([sys.executable, "-m", "edgepose.cli", "zones", "split", "--calibration", path,
                          "--zones", str(len(rig) + 1), "--out", str(tmp_path / "x")], capture_output=True, text=True)
    assert run.returncode == 2 and f"give 1 to {len(rig)}" in run.stderr


def test_split_refuses_a_host_no_endpoint_can_name(site, tmp_path):
    """--hosts goes into every endpoint the merger and the sensors connect to: 'bad host' would be written into
    merger.yaml and sensors.yaml and only fail when the merger starts."""
    path, _, _ = site
    run = subprocess.run([sys.executable, "-m", "edgepose.cli", "zones", "split", "--calibration", path,
                          "--zones", "3", "--hosts", "10.0.0.2,bad host,zone3.lan", "--out", str(tmp_path / "x")],
                         capture_output=True, text=True)
    assert run.returncode == 2 and not (tmp_path / "x").exists()
    assert run.stderr.strip().splitlines() == [
        "edgepose: error: --hosts 'bad host': give host names or IP addresses (e.g. 10.0.0.2), comma-separated"]

def test_play_sends_each_camera_to_every_zone_that_holds_it(site, tmp_path):
    """`edgepose zones play` against PULL sockets bound where the zone backends would be: each zone gets the
    frames of its own and its shared cameras, no others."""
    path, _, volume = site
    base = 20000 + free_port() % 12000   # base..base+22, below the kernel's ephemeral ports (32768 on)
    (tmp_path / "base.yaml").write_text(f"association: {{volume_m: {volume}}}\nsecurity: {{mode: plain}}\n")
    split = subprocess.run([sys.executable, "-m", "edgepose.cli", "zones", "split", "--calibration", path, "--zones",
                            "3", "--config", str(tmp_path / "base.yaml"), "--out", str(tmp_path / "split"),
                            "--base-port", str(base), "--json"], capture_output=True, text=True)
    assert split.returncode == 0, split.stderr
    manifest = json.loads(split.stdout)
    sim = subprocess.run([sys.executable, "-m", "edgepose.cli", "sim", "detections", "--calibration", path,
                          "--area=-20,-2,20,2", "--persons", "2", "--seconds", "0.5", "--fps", "10",
                          "--out", str(tmp_path / "rec")], capture_output=True, text=True)
    assert sim.returncode == 0, sim.stderr
    context = zmq.Context()
    pulls = []
    for zone in manifest["zones"]:
        pull = context.socket(zmq.PULL)
        pull.setsockopt(zmq.LINGER, 0)
        pull.bind(zone["endpoints"]["frames"].replace("*", "127.0.0.1"))
        pulls.append(pull)
    play = subprocess.run([sys.executable, "-m", "edgepose.cli", "zones", "play", "--split", str(tmp_path / "split"),
                           "--openpose", str(tmp_path / "rec" / "pose"), "--layout", "coco17", "--fps", "10", "--json"],
                          capture_output=True, text=True, timeout=120)
    assert play.returncode == 0, play.stderr
    try:
        for pull, zone in zip(pulls, manifest["zones"]):
            seen = {}
            while pull.poll(1000):
                frame = decode_frame2d(pull.recv())
                seen.setdefault(frame.sensor_id, set()).add(frame.seq)
            assert sorted(seen) == sorted(zone["cameras"]), zone["name"]
            assert all(seqs == set(range(5)) for seqs in seen.values())
    finally:
        for pull in pulls:
            pull.close()
        context.term()


def test_zone_split_options_are_named_as_flags(tmp_path):
    """The split's checks named its Python parameters (share_ratio 2.0: ...), not the flags to fix."""
    calibration = str(tmp_path / "rig.toml")
    save_calibration(calibration, make_rig("h36m").cameras)
    for flag, value, rest in (("--zones", "9", "9: give 1 to 4 (the number of cameras) zones"),
                              ("--share-ratio", "2", "2.0: a fraction in (0, 1], such as 0.5"),
                              ("--min-shared", "-1", "-1: a number of cameras >= 0, such as 2"),
                              ("--balance-slack", "nan", "nan: a fraction of the cameras in [0, 0.5), such as 0.1")):
        options = {"--zones": "2", flag: value}
        done = subprocess.run([sys.executable, "-m", "edgepose.cli", "zones", "split", "--calibration", calibration,
                               "--out", str(tmp_path / "split"), *[item for pair in options.items() for item in pair]],
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 2 and done.stderr.strip().splitlines() == [f"edgepose: error: {flag} {rest}"]
