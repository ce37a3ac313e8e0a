"""`edgepose provision`: inventory validation, one bundle per board, and applying a bundle to a root."""

import argparse
import json
import os
import subprocess
import sys

import pytest
import yaml
from edgepose.cli import fleet_commands, provision
from edgepose.cli.errors import CliError
from edgepose.proto import keys
from edgepose.proto.config import load_sensor_config

K = [[500.0, 0.0, 319.5], [0.0, 501.0, 239.5], [0.0, 0.0, 1.0]]


def run_cli(argv):
    parser = argparse.ArgumentParser(prog="edgepose")
    fleet_commands.register(parser.add_subparsers())
    args = parser.parse_args(argv)
    return args.func(args)


@pytest.fixture
def site(tmp_path):
    """An inventory of two boards (inline intrinsics and a calibration file) with server keys."""
    keys.generate_keypair("backend", str(tmp_path / "keys"))
    keys.generate_keypair("fleet", str(tmp_path / "keys"))
    (tmp_path / "calib").mkdir()
    (tmp_path / "calib" / "cam2.yaml").write_text(yaml.safe_dump({"size": [1280, 720], "K": K}))
    doc = {
        "backend": {"host": "10.0.0.2", "public_key": "keys/backend.key"},
        "fleet": {"public_key": "keys/fleet.key"},
        "defaults": {"camera": {"fps": 30}, "detector": {"period_s": 0.5}},
        "boards": [
            {"sensor_id": "cam1", "serial": "0a1b2c", "camera": {"size": [640, 480], "K": K,
                                                                 "dist": [0.1, -0.2, 0.0, 0.0, 0.01]}},
            {"sensor_id": "cam2", "hostname": "ceiling-north", "calibration": "calib/cam2.yaml",
             "backend": "10.0.0.3"},
        ],
    }
    path = tmp_path / "boards.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path, doc


def write(path, doc):
    path.write_text(yaml.safe_dump(doc))
    return str(path)


def test_bundles_per_board(site, tmp_path, capsys):
    inventory, _ = site
    out = tmp_path / "out"
    assert run_cli(["provision", "--inventory", str(inventory), "--out", str(out)]) == 0
    assert "wrote bundle" in capsys.readouterr().out
    for sid in ("cam1", "cam2"):
        bundle = out / sid
        assert sorted(os.listdir(bundle)) == ["bundle.yaml", "camera.yaml", "chrony-server.conf", "keys",
                                              "sensor.yaml"]
        assert sorted(os.listdir(bundle / "keys")) == sorted(["backend.key", "fleet.key", f"{sid}.key",
                                                              f"{sid}.key_secret"])
        assert os.stat(bundle).st_mode & 0o777 == 0o700
        assert os.stat(bundle / "keys" / f"{sid}.key_secret").st_mode & 0o777 == 0o600
        assert (bundle / "keys" / "backend.key").read_text() == (tmp_path / "keys/backend.key").read_text()
        assert (out / "allowlist" / "sensors" / f"{sid}.key").read_text() == (bundle / "keys" / f"{sid}.key").read_text()
    cam1 = yaml.safe_load((out / "cam1/sensor.yaml").read_text())
    assert cam1["sensor"] == {"id": "cam1"} and cam1["version"] == 1
    assert cam1["camera"] == {"source": "/dev/video0", "width": 640, "height": 480, "fps": 30}
    assert cam1["models"]["pose"]["cpu"] == "/etc/edgepose/models/pose_landmark_full.tflite"
    assert load_sensor_config(str(out / "cam1/sensor.yaml"))["sensor"]["id"] == "cam1"
    assert cam1["detector"] == {"period_s": 0.5}
    assert cam1["sender"]["endpoint"] == "tcp://10.0.0.2:5555"
    assert cam1["feedback"]["endpoint"] == "tcp://10.0.0.2:5556"
    cam2 = yaml.safe_load((out / "cam2/sensor.yaml").read_text())
    assert cam2["camera"]["width"] == 1280 and cam2["sender"]["endpoint"] == "tcp://10.0.0.3:5555"
    assert (out / "cam2/chrony-server.conf").read_text().startswith("server 10.0.0.3 iburst")
    manifest = yaml.safe_load((out / "cam2/bundle.yaml").read_text())
    assert manifest["hostname"] == "ceiling-north" and manifest["fleet_endpoint"] == "tcp://10.0.0.2:5560"
    camera = yaml.safe_load((out / "cam1/camera.yaml").read_text())
    assert camera["K"] == K and camera["dist"] == [0.1, -0.2, 0.0, 0.0, 0.01]
    assert yaml.safe_load((out / "cam1/bundle.yaml").read_text())["hostname"] == "edgepose-cam1"


def test_rerun_keeps_each_boards_keypair(site, tmp_path):
    inventory, _ = site
    out = tmp_path / "out"
    run_cli(["provision", "--inventory", str(inventory), "--out", str(out)])
    first = (out / "cam1/keys/cam1.key_secret").read_text()
    run_cli(["provision", "--inventory", str(inventory), "--out", str(out)])
    assert (out / "cam1/keys/cam1.key_secret").read_text() == first
    assert first != (out / "cam2/keys/cam2.key_secret").read_text()


@pytest.mark.parametrize("change, message", [
    (lambda d: d.pop("boards"), "boards must be a non-empty list"),
    (lambda d: d.update(sensors=[]), "unknown keys \\['sensors'\\]"),
    (lambda d: d["backend"].update(host="not a host!"), "backend.host must be a host name"),
    (lambda d: d["fleet"].pop("public_key"), "edgepose keys generate fleet"),
    (lambda d: d["fleet"].update(endpoint="udp://x"), "fleet.endpoint must look like tcp://HOST:PORT"),
    (lambda d: d["boards"][1].update(sensor_id="cam1"), "sensor_id 'cam1' is already used by boards\\[0\\]"),
    (lambda d: d["boards"][0].update(sensor_id="cam 1"), "sensor_id must be"),
    (lambda d: d["boards"][0].update(hostname="Bad_Host"), "\\(cam1\\).hostname must be"),
    (lambda d: d["boards"][0].update(calibration="x.yaml"), "exactly one of camera .* or calibration"),
    (lambda d: d["boards"][0]["camera"].update(K=[[1, 2], [3, 4]]), "camera.K must be a 3x3"),
    (lambda d: d["boards"][0]["camera"].update(K=[[0, 0, 1], [0, 5, 1], [0, 0, 1]]), "fx, fy > 0"),
    (lambda d: d["boards"][0]["camera"].update(size=[640]), "size must be \\[width, height\\]"),
    (lambda d: d["boards"][0]["camera"].update(dist=[0.1, "x", 0, 0]), "dist must be 4, 5, 8"),
    (lambda d: d["boards"][0].update(serial="ab/cd"), "serial must be"),
    (lambda d: d["boards"][1].update(calibration="calib/missing.yaml"), "cannot read calibration"),
    (lambda d: d["defaults"].update(feedback={"alpha": 0.5, "beta": 0.6}), "alpha \\+ feedback.beta"),
    (lambda d: d["defaults"].update(camera={"fps": "fast"}), "camera.fps"),
])
def test_invalid_inventory_is_refused_with_the_field(site, tmp_path, change, message):
    _, doc = site
    change(doc)
    bad = write(tmp_path / "bad.yaml", doc)
    with pytest.raises(CliError, match=message):
        run_cli(["provision", "--inventory", bad, "--out", str(tmp_path / "out")])
    assert not (tmp_path / "out").exists()


def test_not_yaml_and_missing_arguments(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("boards: [unclosed\n")
    with pytest.raises(CliError, match="not valid YAML"):
        run_cli(["provision", "--inventory", str(bad), "--out", str(tmp_path / "o")])
    with pytest.raises(CliError, match="--inventory FILE and --out DIR"):
        run_cli(["provision", "--inventory", str(bad)])


def test_apply_bundle_into_a_root(site, tmp_path, capsys):
    inventory, _ = site
    out = tmp_path / "out"
    run_cli(["provision", "--inventory", str(inventory), "--out", str(out)])
    root = tmp_path / "root"
    (root / "etc/chrony").mkdir(parents=True)
    (root / "etc/chrony/chrony.conf").write_text("pool 2.debian.pool.ntp.org iburst\n")
    (root / "etc/hosts").write_text("127.0.0.1\tlocalhost\n127.0.1.1\tundefined-calf\n")
    (root / "usr/share/edgepose").mkdir(parents=True)
    template = root / "usr/share/edgepose/chrony-edgepose.conf"
    template.write_text("include /etc/edgepose/chrony-server.conf\n")
    bundle = out / "cam2"
    code = run_cli(["provision", "--apply", str(tmp_path / "absent"), "--apply", str(bundle),
                    "--root", str(root), "--remove"])
    assert code == 0 and "sensor cam2" in capsys.readouterr().out
    state = root / "var/lib/edgepose"
    assert not bundle.exists()  # the secret key does not stay on the boot partition
    assert yaml.safe_load((state / "sensor.yaml").read_text())["sensor"]["id"] == "cam2"
    assert yaml.safe_load((state / "camera.yaml").read_text())["size"] == [1280, 720]
    assert os.stat(state / "keys").st_mode & 0o777 == 0o700
    assert keys.load_secret_key(str(state / "keys/cam2.key_secret"))
    assert os.stat(state / "keys/backend.key").st_mode & 0o777 == 0o644
    assert (root / "etc/edgepose/chrony-server.conf").read_text().startswith("server 10.0.0.3 ")
    assert (root / "etc/chrony/chrony.conf").read_text().startswith("include /etc/edgepose/")
    assert (root / "etc/chrony/chrony.conf.orig").read_text().startswith("pool ")
    assert (root / "etc/hostname").read_text() == "ceiling-north\n"
    assert (root / "etc/hosts").read_text() == "127.0.0.1\tlocalhost\n127.0.1.1\tceiling-north\n"
    assert yaml.safe_load((state / "provisioned.yaml").read_text())["sensor_id"] == "cam2"
    assert run_cli(["provision", "--apply", str(bundle), "--root", str(root)]) == 0  # nothing left: no-op


def test_apply_refuses_a_damaged_or_foreign_bundle(site, tmp_path):
    inventory, _ = site
    out = tmp_path / "out"
    run_cli(["provision", "--inventory", str(inventory), "--out", str(out)])
    with pytest.raises(provision.ProvisionError, match="serial 0a1b2c .* this board is ffff"):
        provision.apply_bundle(str(out / "cam1"), root=str(tmp_path / "r"), board_serial="ffff")
    os.chmod(out / "cam1/keys/cam1.key_secret", 0o644)
    with pytest.raises(CliError, match="chmod 600"):
        run_cli(["provision", "--apply", str(out / "cam1"), "--root", str(tmp_path / "r")])
    os.unlink(out / "cam2/keys/fleet.key")
    with pytest.raises(CliError, match="lacks keys/fleet.key"):
        run_cli(["provision", "--apply", str(out / "cam2"), "--root", str(tmp_path / "r")])
    assert not (tmp_path / "r/var/lib/edgepose/sensor.yaml").exists()


def test_edgepose_command_end_to_end(site, tmp_path):
    """The installed `edgepose` entry point: provision writes bundles; bad input exits 2 with one line."""
    inventory, doc = site
    edgepose = [sys.executable, "-m", "edgepose.cli"]
    ok = subprocess.run(edgepose + ["provision", "--inventory", str(inventory), "--out", str(tmp_path / "o"),
                                    "--json"], capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0, ok.stderr
    assert len(json.loads(ok.stdout)["bundles"]) == 2
    doc["boards"][0]["camera"]["K"] = "eye"
    bad = subprocess.run(edgepose + ["provision", "--inventory", write(tmp_path / "bad.yaml", doc), "--out",
                                     str(tmp_path / "p")], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2
    assert bad.stderr.startswith("edgepose: error: ") and "camera.K must be a 3x3" in bad.stderr
    assert bad.stderr.count("\n") == 1
