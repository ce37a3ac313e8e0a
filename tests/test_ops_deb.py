"""The Mendel .deb: builds with dpkg-deb, has the right control fields, files, modes and scripts, and
installs into (and purges from) a scratch root with dpkg."""

import os
import subprocess
import sys

import pytest
from helpers_ops import REPO, require_tool

sys.path.insert(0, str(REPO / "images"))
import build_deb  # noqa: E402

DEB_NAME = "edgepose_9.8.7_all.deb"


@pytest.fixture(scope="module")
def deb(tmp_path_factory):
    require_tool("dpkg-deb", "dpkg")
    models = tmp_path_factory.mktemp("models")
    (models / "pose.yaml").write_text("name: pose\n")
    return build_deb.build(str(tmp_path_factory.mktemp("dist")), models=str(models), version="9.8.7")


def dpkg_deb(*args):
    return subprocess.run(["dpkg-deb", *args], capture_output=True, text=True, check=True).stdout


def contents(deb):
    """{path: (mode string, owner)} from `dpkg-deb -c`."""
    out = {}
    for line in dpkg_deb("-c", deb).splitlines():
        mode, owner, _size, _date, _time, path = line.split(None, 5)
        out[path.split(" -> ")[0].lstrip(".")] = (mode, owner)
    return out


def test_builds_named_by_version(deb):
    assert os.path.basename(deb) == DEB_NAME and os.path.getsize(deb) > 0
    assert build_deb.project_version(str(REPO / "pyproject.toml"))


def test_control_fields(deb):
    info = dpkg_deb("-I", deb)
    assert "postinst" in info and "prerm" in info and "conffiles" in info
    names = ("Package", "Version", "Architecture", "Depends")
    fields = {key: dpkg_deb("-f", deb, key).strip() for key in names}
    assert fields["Package"] == "edgepose" and fields["Version"] == "9.8.7"
    assert fields["Architecture"] == "all"
    depends = [d.strip() for d in fields["Depends"].split(",")]
    assert depends[0] == "python3 (>= 3.7)"
    names = [d.split(" (")[0] for d in depends]
    for package in ("python3-numpy", "python3-zmq", "python3-yaml", "python3-protobuf", "python3-opencv",
                    "python3-scipy", "python3-pycoral", "python3-tflite-runtime"):
        assert package in names
    assert "python3-protobuf (>= 3.6.1)" in depends and "python3-yaml (>= 3.13)" in depends  # Debian 10's own
    assert int(dpkg_deb("-f", deb, "Installed-Size")) > 0


def test_file_list_and_modes(deb):
    files = contents(deb)
    site = "/usr/lib/python3/dist-packages/edgepose/"
    for path, mode in [
        ("/usr/bin/edgepose", "-rwxr-xr-x"),
        ("/usr/lib/edgepose/setup-system", "-rwxr-xr-x"),
        ("/lib/systemd/system/edgepose-sensor.service", "-rw-r--r--"),
        ("/lib/systemd/system/edgepose-firstboot.service", "-rw-r--r--"),
        ("/etc/edgepose/sensor.yaml", "-rw-r--r--"),
        ("/etc/edgepose/models/pose.yaml", "-rw-r--r--"),
        ("/usr/share/edgepose/chrony-edgepose.conf", "-rw-r--r--"),
        ("/usr/share/doc/edgepose/copyright", "-rw-r--r--"),
        (site + "device/sdnotify.py", "-rw-r--r--"),
        (site + "proto/keys.py", "-rw-r--r--"),
        (site + "cli/main.py", "-rw-r--r--"),
        (site + "cli/fleet_commands.py", "-rw-r--r--"),
    ]:
        assert files.get(path, (None,))[0] == mode, path
    assert all(owner == "root/root" for _, owner in files.values())
    assert all(mode.startswith("d") and mode == "drwxr-xr-x" for path, (mode, _) in files.items()
               if path.endswith("/"))
    packaged = {path[len(site):].split("/")[0] for path in files if path.startswith(site) and path != site}
    assert packaged == {"proto", "device", "cli"}  # the sensor needs no backend or simulator
    assert not any("__pycache__" in path or path.endswith(".pyc") for path in files)
    # every module of the three packages is in, nothing else
    for name in ("proto", "device", "cli"):
        expected = {f for f in os.listdir(REPO / name) if f.endswith((".py", ".proto"))}
        prefix = site + name + "/"
        inside = {p[len(prefix):] for p in files if p.startswith(prefix) and not p.endswith("/")}
        assert inside == expected


def test_maintainer_scripts(deb, tmp_path):
    control = tmp_path / "DEBIAN"
    subprocess.run(["dpkg-deb", "-e", deb, str(control)], check=True)
    assert (control / "conffiles").read_text().split() == ["/etc/edgepose/sensor.yaml",
                                                             "/etc/edgepose/models/pose.yaml"]
    for script in ("postinst", "prerm", "postrm"):
        path = control / script
        assert os.stat(path).st_mode & 0o777 == 0o755
        assert path.read_text().startswith("#!/bin/sh\n")
        subprocess.run(["sh", "-n", str(path)], check=True)  # syntax
    sums = dict(line.split("  ", 1)[::-1] for line in (control / "md5sums").read_text().splitlines())
    assert "usr/bin/edgepose" in sums and "etc/edgepose/sensor.yaml" not in sums  # conffiles: in status
    postinst = (control / "postinst").read_text()
    assert "setup-system" in postinst and "enable edgepose-sensor.service" in postinst
    assert "systemctl stop edgepose-sensor.service" in (control / "prerm").read_text()


@pytest.fixture
def scratch_root(tmp_path):
    """An empty system root that dpkg can install into: its own dpkg database and user files."""
    if os.geteuid() != 0:
        pytest.skip("installing into a scratch root creates a user there (useradd --prefix): needs root")
    require_tool("dpkg", "dpkg")
    root = tmp_path / "root"
    for folder in ("var/lib/dpkg/info", "var/lib/dpkg/updates", "etc"):
        (root / folder).mkdir(parents=True)
    for name, text in [("var/lib/dpkg/status", ""), ("var/lib/dpkg/available", ""),
                       ("etc/passwd", "root:x:0:0:root:/root:/bin/sh\n"), ("etc/group", "root:x:0:\n"),
                       ("etc/shadow", "root:*:19000:0:99999:7:::\n"), ("etc/gshadow", "root:*::\n")]:
        (root / name).write_text(text)
    return root


def dpkg(root, *args):
    return subprocess.run(["dpkg", f"--root={root}", "--force-script-chrootless", "--force-depends",
                           "--log=/dev/null", *args], capture_output=True, text=True, timeout=120)


def test_installs_into_scratch_root_and_purges(deb, scratch_root):
    root = scratch_root
    result = dpkg(root, "-i", deb)
    assert result.returncode == 0, result.stderr
    assert (root / "lib/systemd/system/edgepose-sensor.service").read_text() == \
        (REPO / "systemd/edgepose-sensor.service").read_text()
    assert (root / "etc/edgepose/sensor.yaml").read_text() == build_deb.default_sensor_config()
    assert os.access(root / "usr/bin/edgepose", os.X_OK)
    wants = root / "etc/systemd/system/multi-user.target.wants"
    assert os.readlink(wants / "edgepose-sensor.service") == "/lib/systemd/system/edgepose-sensor.service"
    assert (wants / "edgepose-firstboot.service").is_symlink()
    status = dpkg(root, "-s", "edgepose").stdout
    assert "Status: install ok installed" in status and "/etc/edgepose/sensor.yaml" in status
    # postinst made the service user with the device groups, and its state folder
    passwd = dict(line.split(":", 1) for line in (root / "etc/passwd").read_text().splitlines())
    assert passwd["edgepose"].endswith(":/var/lib/edgepose:/usr/sbin/nologin")
    uid = int(passwd["edgepose"].split(":")[1])
    group_lines = (root / "etc/group").read_text().splitlines()
    groups = {line.split(":")[0]: line.split(":")[3] for line in group_lines}
    assert "edgepose" in groups["video"].split(",") and "edgepose" in groups["apex"].split(",")
    state = root / "var/lib/edgepose"
    assert os.stat(state).st_uid == uid and os.stat(state).st_mode & 0o777 == 0o750
    assert os.stat(state / "keys").st_mode & 0o777 == 0o700
    assert (state / "sensor.yaml").read_text() == (root / "etc/edgepose/sensor.yaml").read_text()
    # the installed modules import from the root alone (no site-packages, no editable checkout)
    site = root / "usr/lib/python3/dist-packages"
    probe = subprocess.run([sys.executable, "-S", "-c",
                            "import edgepose.device.sdnotify as s, edgepose.proto.keys as k; "
                            "print(s.__file__); print(k.__file__)"],
                           env={"PYTHONPATH": str(site), "PATH": os.environ["PATH"]},
                           capture_output=True, text=True)
    assert probe.returncode == 0, probe.stderr
    assert all(line.startswith(str(site)) for line in probe.stdout.split())
    verify = dpkg(root, "--verify", "edgepose")
    assert verify.returncode == 0 and verify.stdout == ""
    # reinstalling is idempotent (setup-system runs again over an existing user)
    assert dpkg(root, "-i", deb).returncode == 0
    result = dpkg(root, "--purge", "edgepose")
    assert result.returncode == 0, result.stderr
    assert not (root / "lib/systemd/system/edgepose-sensor.service").exists()
    assert not (wants / "edgepose-sensor.service").is_symlink()
    assert not (root / "etc/edgepose/sensor.yaml").exists() and not state.exists()


def test_refuses_missing_models_folder(tmp_path):
    with pytest.raises(build_deb.BuildError, match="--models .* is not a folder"):
        build_deb.build(str(tmp_path), models=str(tmp_path / "nope"), version="1.0")
