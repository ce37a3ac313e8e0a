"""First boot survives a SIGKILL at every step: `edgepose provision --apply` in a real subprocess, killed by
its test hook (EDGEPOSE_PROVISION_KILL_AFTER) after each step, then run again until it succeeds."""

import os
import shutil
import subprocess
import sys

import pytest
import yaml
from edgepose.cli import provision
from edgepose.proto import keys

K = [[500.0, 0.0, 319.5], [0.0, 501.0, 239.5], [0.0, 0.0, 1.0]]


def make_site(base):
    """A bundle for one board and a board root (Debian's chrony.conf and hosts, the packaged template)."""
    keys.generate_keypair("backend", str(base / "keys"))
    keys.generate_keypair("fleet", str(base / "keys"))
    inventory = base / "boards.yaml"
    inventory.write_text(yaml.safe_dump({
        "backend": {"host": "10.0.0.2", "public_key": "keys/backend.key"},
        "fleet": {"public_key": "keys/fleet.key"},
        "boards": [{"sensor_id": "cam1", "camera": {"size": [640, 480], "K": K}}]}))
    bundle = provision.write_bundles(provision.load_inventory(str(inventory)), str(base / "boot"))[0]
    root = base / "root"
    (root / "etc/chrony").mkdir(parents=True)
    (root / "etc/chrony/chrony.conf").write_text("pool 2.debian.pool.ntp.org iburst\n")
    (root / "etc/hosts").write_text("127.0.0.1\tlocalhost\n127.0.1.1\tundefined-calf\n")
    (root / "usr/share/edgepose").mkdir(parents=True)
    (root / "usr/share/edgepose/chrony-edgepose.conf").write_text("include /etc/edgepose/chrony-server.conf\n")
    return bundle, root


def apply(bundle, root, kill_after=None):
    env = dict(os.environ)
    env.pop(provision.KILL_AFTER_ENV, None)
    if kill_after:
        env[provision.KILL_AFTER_ENV] = kill_after
    return subprocess.run([sys.executable, "-m", "edgepose.cli", "provision", "--apply", str(bundle), "--root",
                           str(root), "--remove"], env=env, capture_output=True, text=True, timeout=120)


def snapshot(base, root):
    """Every file under the root: mode and content, with this site's own folder name taken out."""
    out = {}
    for folder, _, names in os.walk(root):
        for name in names:
            path = os.path.join(folder, name)
            text = open(path).read().replace(str(base), "BASE")
            out[os.path.relpath(path, root)] = (os.stat(path).st_mode & 0o777, text)
    return out


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    """One site (bundle and board root) before first boot; each test applies its own copy."""
    base = tmp_path_factory.mktemp("pristine")
    make_site(base)
    return base


def copy_site(pristine, base):
    shutil.copytree(str(pristine), str(base / "site"))
    return str(base / "site/boot/cam1"), base / "site/root"


@pytest.fixture(scope="module")
def reference(pristine, tmp_path_factory):
    """The end state of an uninterrupted apply."""
    base = tmp_path_factory.mktemp("reference")
    bundle, root = copy_site(pristine, base)
    done = apply(bundle, root)
    assert done.returncode == 0, done.stderr
    return snapshot(base, root)


def check_end_state(base, bundle, root, reference):
    secret_key = os.path.join(bundle, "keys", "cam1" + keys.SECRET_SUFFIX)
    assert not os.path.exists(bundle) and not os.path.exists(bundle + provision.REMOVING_SUFFIX), secret_key
    assert snapshot(base, root) == reference
    assert provision.read_status(str(root))["state"] == "done"


def test_uninterrupted_apply_end_state(reference):
    files = reference
    assert yaml.safe_load(files["var/lib/edgepose/provisioned.yaml"][1])["sensor_id"] == "cam1"
    assert files["var/lib/edgepose/keys/cam1.key_secret"][0] == 0o600
    assert files["etc/hostname"][1] == "edgepose-cam1\n"
    status = yaml.safe_load(files[provision.STATUS_FILE][1])
    assert status["state"] == "done" and status["done"] == list(provision.APPLY_STEPS)


@pytest.mark.parametrize("point", provision.KILL_POINTS)
def test_killed_at_a_step_then_booted_again(tmp_path, pristine, reference, point):
    bundle, root = copy_site(pristine, tmp_path)
    killed = apply(bundle, root, kill_after=point)
    assert killed.returncode == -9, killed.stderr
    again = apply(bundle, root)
    assert again.returncode == 0, again.stderr
    check_end_state(tmp_path, bundle, root, reference)


def test_killed_at_every_step_in_turn(tmp_path, pristine, reference):
    bundle, root = copy_site(pristine, tmp_path)
    for point in provision.KILL_POINTS[:-1]:  # after the marker the unit no longer runs at all
        assert apply(bundle, root, kill_after=point).returncode == -9
    assert apply(bundle, root).returncode == 0
    check_end_state(tmp_path, bundle, root, reference)


def test_a_failing_step_is_named_in_the_journal_and_the_status(tmp_path, pristine, reference):
    bundle, root = copy_site(pristine, tmp_path)
    (root / "etc/hostname").mkdir()  # a folder where the hostname file goes: the hostname step fails
    failed = apply(bundle, root)
    assert failed.returncode != 0
    assert "provisioning failed at step hostname" in failed.stderr and "fix:" in failed.stderr
    status = provision.read_status(str(root))
    assert status["state"] == "failed" and status["step"] == "hostname" and status["fix"]
    assert status["done"] == ["check", "keys", "config", "time"]
    assert os.path.isdir(bundle)  # not removed: the next boot applies it again
    (root / "etc/hostname").rmdir()
    assert apply(bundle, root).returncode == 0
    check_end_state(tmp_path, bundle, root, reference)


def test_a_foreign_bundle_fails_at_check(tmp_path, pristine):
    bundle, root = copy_site(pristine, tmp_path)
    with open(os.path.join(bundle, "bundle.yaml")) as f:
        manifest = yaml.safe_load(f)
    manifest["serial"] = "0a1b2c"
    with open(os.path.join(bundle, "bundle.yaml"), "w") as f:
        yaml.safe_dump(manifest, f)
    with pytest.raises(provision.ApplyError, match="step check: .*this board is ffff"):
        provision.apply_first([bundle], root=str(root), board_serial="ffff", remove=True)
    assert provision.read_status(str(root))["step"] == "check" and os.path.isdir(bundle)
    assert not (root / "var/lib/edgepose/keys").exists()
