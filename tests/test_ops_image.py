"""images/flash_image.py on small ext4 images the test builds: files, enabled units and the bundle land
in the copy (read back with debugfs); corrupt, sparse and non-ext4 images are refused."""

import hashlib
import os
import re
import subprocess
import sys

import pytest
import yaml
from helpers_ops import REPO, require_tool

sys.path.insert(0, str(REPO / "images"))
import build_deb  # noqa: E402

FLASH = str(REPO / "images" / "flash_image.py")
K = [[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]]


@pytest.fixture(scope="module")
def tools():
    require_tool("debugfs", "e2fsprogs")
    require_tool("mke2fs", "e2fsprogs")
    require_tool("dpkg-deb", "dpkg")


@pytest.fixture(scope="module")
def deb(tools, tmp_path_factory):
    return build_deb.build(str(tmp_path_factory.mktemp("dist")), version="1.2.3")


BASE_FILES = ("Package: base-files\nStatus: install ok installed\nPriority: required\nVersion: 10.3\n"
              "Architecture: arm64\nMaintainer: Debian <debian@localhost>\nDescription: base system\n"
              " directory tree\n")


def make_image(tmp_path, name="rootfs.img", fs_type="ext4"):
    """A tiny Mendel-like root (folders, a file, a dpkg database), made into an ext4 image with mke2fs -d."""
    tree = tmp_path / (name + ".d")
    for folder in ("etc/systemd/system", "lib/systemd/system", "usr/bin", "var/lib/dpkg/info", "boot"):
        (tree / folder).mkdir(parents=True, exist_ok=True)
    (tree / "etc/hostname").write_text("undefined-calf\n")
    (tree / "var/lib/dpkg/status").write_text(BASE_FILES)
    image = tmp_path / name
    subprocess.run(["mke2fs", "-q", "-F", "-t", fs_type, "-d", str(tree), str(image), "16M"], check=True,
                   capture_output=True)
    return image


@pytest.fixture
def bundle(tmp_path):
    from edgepose.cli import provision
    from edgepose.proto import keys

    keys.generate_keypair("backend", str(tmp_path / "keys"))
    keys.generate_keypair("fleet", str(tmp_path / "keys"))
    inventory = tmp_path / "boards.yaml"
    inventory.write_text(yaml.safe_dump({
        "backend": {"host": "10.0.0.2", "public_key": "keys/backend.key"},
        "fleet": {"public_key": "keys/fleet.key"},
        "boards": [{"sensor_id": "cam7", "camera": {"size": [640, 480], "K": K}}]}))
    return provision.write_bundles(provision.load_inventory(str(inventory)), str(tmp_path / "bundles"))[0]


def flash(*args):
    return subprocess.run([sys.executable, FLASH, *map(str, args)], capture_output=True, text=True,
                          timeout=120)


def debugfs(image, request):
    return subprocess.run(["debugfs", "-R", request, str(image)], capture_output=True, text=True,
                          check=True).stdout


def ls(image, folder):
    """{name: octal mode} of a folder in the image."""
    out = {}
    for line in debugfs(image, f"ls -p {folder}").splitlines():
        fields = line.split("/")
        if len(fields) >= 7 and fields[5] not in (".", ".."):
            out[fields[5]] = int(fields[2], 8)
    return out


def dump(image, path, tmp_path):
    target = tmp_path / "dumped"
    debugfs(image, f"dump {path} {target}")
    data = target.read_bytes()
    target.unlink()
    return data


def digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_copy_has_package_enabled_units_and_bundle(deb, bundle, tmp_path):
    image = make_image(tmp_path)
    before = digest(image)
    out = tmp_path / "cam7.img"
    result = flash("--rootfs", image, "--out", out, "--deb", deb, "--bundle", bundle)
    assert result.returncode == 0, result.stderr
    assert digest(image) == before  # the input stays as it was
    units = ls(out, "/lib/systemd/system")
    assert units["edgepose-sensor.service"] == 0o100644 and units["edgepose-firstboot.service"] == 0o100644
    assert dump(out, "/lib/systemd/system/edgepose-sensor.service", tmp_path) == \
        (REPO / "systemd/edgepose-sensor.service").read_bytes()
    assert ls(out, "/usr/bin")["edgepose"] == 0o100755
    assert "sdnotify.py" in ls(out, "/usr/lib/python3/dist-packages/edgepose/device")
    assert dump(out, "/etc/edgepose/sensor.yaml", tmp_path).decode() == build_deb.default_sensor_config()
    wants = ls(out, "/etc/systemd/system/multi-user.target.wants")
    assert wants == {"edgepose-sensor.service": 0o120777, "edgepose-firstboot.service": 0o120777}
    link = debugfs(out, "stat /etc/systemd/system/multi-user.target.wants/edgepose-sensor.service")
    assert 'Fast link dest: "/lib/systemd/system/edgepose-sensor.service"' in link
    assert ls(out, "/var/lib")["edgepose-bundle"] == 0o40700
    files = ls(out, "/var/lib/edgepose-bundle")
    assert {"bundle.yaml", "sensor.yaml", "camera.yaml", "chrony-server.conf", "keys"} <= set(files)
    assert ls(out, "/var/lib/edgepose-bundle/keys")["cam7.key_secret"] == 0o100600
    sensor = yaml.safe_load(dump(out, "/var/lib/edgepose-bundle/sensor.yaml", tmp_path))
    assert sensor["sensor"]["id"] == "cam7"
    assert dump(out, "/etc/hostname", tmp_path) == b"undefined-calf\n"  # untouched: first boot sets it
    check = subprocess.run(["e2fsck", "-fn", str(out)], capture_output=True, text=True)
    assert check.returncode == 0, check.stdout


def test_customising_twice_replaces_files_cleanly(deb, tmp_path):
    first = tmp_path / "first.img"
    assert flash("--rootfs", make_image(tmp_path), "--out", first, "--deb", deb).returncode == 0
    second = tmp_path / "second.img"
    result = flash("--rootfs", first, "--out", second, "--deb", deb)
    assert result.returncode == 0, result.stderr
    assert "edgepose-sensor.service" in ls(second, "/etc/systemd/system/multi-user.target.wants")
    assert "edgepose-bundle" not in ls(second, "/var/lib")


def test_refuses_wrong_and_corrupt_images(deb, tmp_path):
    zeros = tmp_path / "zeros.img"
    zeros.write_bytes(bytes(1 << 20))
    sparse = tmp_path / "sparse.img"
    sparse.write_bytes(bytes.fromhex("3aff26ed") + bytes(4096))
    ext2 = make_image(tmp_path, "ext2.img", fs_type="ext2")
    corrupt = make_image(tmp_path, "corrupt.img")
    with open(corrupt, "r+b") as f:  # scribble over the group descriptors (1 KiB blocks: block 2)
        f.seek(2048)
        f.write(bytes(range(256)) * 4)
    for image, message in [(zeros, "not an ext2/3/4 file system image"),
                           (sparse, "Android sparse image: convert it first with `simg2img"),
                           (ext2, "ext2/ext3 file system, not ext4"),
                           (corrupt, "damaged ext4 file system \\(e2fsck -fn exit"),
                           (tmp_path / "missing.img", "cannot read image")]:
        out = tmp_path / "out.img"
        result = flash("--rootfs", image, "--out", out, "--deb", deb)
        assert result.returncode == 2, (image, result.stderr)
        assert result.stderr.startswith("flash_image: error: ")
        assert re.search(message, result.stderr), result.stderr
        assert not out.exists() and not (tmp_path / "out.img.partial").exists()


def test_refuses_an_unsafe_bundle_and_writing_over_the_input(deb, bundle, tmp_path):
    image = make_image(tmp_path)
    os.chmod(os.path.join(bundle, "keys", "cam7.key_secret"), 0o644)
    result = flash("--rootfs", image, "--out", tmp_path / "o.img", "--deb", deb, "--bundle", bundle)
    assert result.returncode == 2 and "chmod 600" in result.stderr
    result = flash("--rootfs", image, "--out", image, "--deb", deb)
    assert result.returncode == 2 and "is the input image" in result.stderr


def test_package_is_registered_in_the_images_dpkg_database(deb, tmp_path):
    """dpkg itself, pointed at the image's files, sees edgepose installed and its files intact."""
    require_tool("dpkg", "dpkg")
    first = tmp_path / "first.img"
    assert flash("--rootfs", make_image(tmp_path), "--out", first, "--deb", deb).returncode == 0
    out = tmp_path / "out.img"
    assert flash("--rootfs", first, "--out", out, "--deb", deb).returncode == 0  # re-registering replaces
    tree = tmp_path / "tree"
    tree.mkdir()
    debugfs(out, f"rdump / {tree}")
    status = (tree / "var/lib/dpkg/status").read_text()
    assert status.startswith(BASE_FILES) and status.count("Package: edgepose\n") == 1

    def dpkg(*args):
        return subprocess.run(["dpkg", f"--root={tree}", *args], capture_output=True, text=True, timeout=60)

    shown = dpkg("-s", "edgepose")
    assert shown.returncode == 0 and "Status: install ok installed" in shown.stdout
    assert "Version: 1.2.3" in shown.stdout and " /etc/edgepose/sensor.yaml " in shown.stdout
    listed = dpkg("-L", "edgepose").stdout.split()
    assert "/usr/bin/edgepose" in listed and "/lib/systemd/system/edgepose-sensor.service" in listed
    verify = dpkg("--verify", "edgepose")
    assert verify.returncode == 0 and verify.stdout == "", verify.stdout
    (tree / "usr/bin/edgepose").write_text("tampered\n")  # and the check can fail
    assert "/usr/bin/edgepose" in dpkg("--verify", "edgepose").stdout
