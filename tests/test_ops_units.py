"""systemd units: `systemd-analyze verify` accepts each one, and the sensor unit fits systemd 241."""

import os
import pathlib
import shutil
import subprocess

import pytest
from helpers_ops import SYSTEMD_DIR, UNITS, require_tool, unit_entries, values

SENSOR = SYSTEMD_DIR / "edgepose-sensor.service"

# Directives that Mendel's systemd 241 does not know (first version that has them).
NEWER_THAN_241 = {
    "ProtectHostname": 242, "RestrictSUIDSGID": 242, "ProtectKernelLogs": 244, "ProtectClock": 245,
    "LogNamespace": 245, "ProtectProc": 247, "ProcSubset": 247, "SystemCallLog": 247,
    "LoadCredential": 247, "RestrictFileSystems": 250, "ExecSearchPath": 250, "PrivateIPC": 248,
}


@pytest.fixture(scope="module")
def scratch_root(tmp_path_factory):
    """A root holding the host's unit library, our units, and stub executables for every ExecStart*."""
    analyze = require_tool("systemd-analyze", "systemd")
    library = next((p for p in (pathlib.Path("/usr/lib/systemd/system"), pathlib.Path("/lib/systemd/system"))
                    if (p / "multi-user.target").exists()), None)
    if library is None:
        pytest.skip("no systemd unit library (multi-user.target): run `apt-get install -y systemd`")
    root = tmp_path_factory.mktemp("root")
    shutil.copytree(library, root / "usr/lib/systemd/system", symlinks=True)
    (root / "etc/systemd/system").mkdir(parents=True)
    for name in UNITS:
        shutil.copy(SYSTEMD_DIR / name, root / "etc/systemd/system" / name)
        for _section, key, value in unit_entries(SYSTEMD_DIR / name):
            if key.startswith("Exec"):
                stub = root / value.lstrip("-@+!").split()[0].lstrip("/")
                stub.parent.mkdir(parents=True, exist_ok=True)
                stub.write_text("#!/bin/sh\nexit 0\n")
                stub.chmod(0o755)
    return analyze, root


def verify(analyze, root, unit):
    return subprocess.run([analyze, "verify", "--man=no", f"--root={root}", unit],
                          capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("unit", UNITS)
def test_systemd_analyze_verify_accepts(scratch_root, unit):
    analyze, root = scratch_root
    result = verify(analyze, root, unit)
    assert result.returncode == 0, result.stderr
    assert result.stderr.strip() == "", result.stderr  # verify only warns about bad values: none allowed


def test_verify_notices_a_bad_directive(scratch_root):
    """The check above can fail: a unit with a wrong value and an unknown key is reported."""
    analyze, root = scratch_root
    broken = root / "etc/systemd/system/edgepose-broken.service"
    text = SENSOR.read_text().replace("DeviceAllow=/dev/video0 rw", "DeviceAllow=/dev/video0 rwz")
    broken.write_text(text.replace("ProtectHome=yes", "ProtectHome=yes\nProtectEverything=yes"))
    try:
        result = verify(analyze, root, broken.name)
    finally:
        os.unlink(broken)
    assert "rwz" in result.stderr and "ProtectEverything" in result.stderr


def test_sensor_unit_fits_systemd_241():
    used = {key for _, key, _ in unit_entries(SENSOR)}
    too_new = {key: NEWER_THAN_241[key] for key in used & set(NEWER_THAN_241)}
    assert not too_new, f"directives newer than systemd 241 (Mendel): {too_new}"


def test_sensor_unit_contract():
    assert values(SENSOR, "Type") == ["notify"]
    run = "/usr/bin/edgepose device run --config /var/lib/edgepose/sensor.yaml"
    assert values(SENSOR, "ExecStart") == [run]
    assert values(SENSOR, "Restart") == ["on-failure"]
    assert values(SENSOR, "WatchdogSec") and values(SENSOR, "StartLimitBurst")
    assert values(SENSOR, "StartLimitIntervalSec")
    assert values(SENSOR, "User") == ["edgepose"]
    assert values(SENSOR, "SupplementaryGroups") == ["video apex"]
    assert values(SENSOR, "StateDirectory") == ["edgepose"]
    assert values(SENSOR, "DevicePolicy") == ["closed"]
    assert sorted(values(SENSOR, "DeviceAllow")) == ["/dev/apex_0 rw", "/dev/video0 rw"]
    assert "PrivateDevices" not in {key for _, key, _ in unit_entries(SENSOR)}
    assert values(SENSOR, "RestrictAddressFamilies") == ["AF_UNIX AF_INET AF_INET6"]
    hardening = ("NoNewPrivileges", "ProtectHome", "PrivateTmp", "ProtectKernelTunables",
                 "ProtectControlGroups")
    for key in hardening:
        assert values(SENSOR, key) == ["yes"], key
    assert values(SENSOR, "ProtectSystem") == ["strict"]
    assert values(SENSOR, "WantedBy") == ["multi-user.target"]


def test_chronyd_accepts_the_sensor_config_with_a_provisioned_server(tmp_path):
    from edgepose.cli.provision import chrony_server_line

    chronyd = require_tool("chronyd", "chrony")
    server = tmp_path / "chrony-server.conf"
    server.write_text(chrony_server_line("10.0.0.2"))
    text = (SYSTEMD_DIR / "chrony-edgepose.conf").read_text()
    config = tmp_path / "chrony.conf"
    config.write_text(text.replace("/etc/edgepose/chrony-server.conf", str(server)))
    result = subprocess.run([chronyd, "-p", "-f", str(config)], capture_output=True, text=True, timeout=30)
    assert result.returncode == 0, result.stderr
    assert "server 10.0.0.2 iburst" in result.stdout and "makestep 0.1 3" in result.stdout
    config.write_text(config.read_text() + "serverr 10.0.0.3\n")  # and chronyd does reject a typo
    assert subprocess.run([chronyd, "-p", "-f", str(config)], capture_output=True, timeout=30).returncode != 0


def test_chrony_config_takes_the_provisioned_server():
    text = (SYSTEMD_DIR / "chrony-edgepose.conf").read_text()
    directives = [line.split()[0] for line in text.splitlines() if line.strip() and not line.startswith("#")]
    assert "include" in directives and "server" not in directives and "pool" not in directives
    assert "include /etc/edgepose/chrony-server.conf" in text
