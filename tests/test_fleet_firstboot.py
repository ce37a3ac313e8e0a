"""A first boot that failed reaches `edgepose fleet status`: a real `provision --apply` fails at a step, the real
config agent reports the status file in its hello over CURVE, and the fleet's status names the step, the error
and when."""
import json
import os
import subprocess
import sys
import time

from edgepose.cli import provision
from edgepose.device.config_agent import ConfigAgent
from edgepose.proto import keys
from edgepose.proto.config import parse_sensor_config
from helpers_fleet import Fleet, Site
from test_ops_firstboot import make_site


def test_a_failed_first_boot_step_shows_in_fleet_status(tmp_path):
    bundle, root = make_site(tmp_path)
    os.remove(str(root / "etc/hosts"))
    (root / "etc/hosts").mkdir()  # the hostname step cannot write /etc/hosts
    done = subprocess.run([sys.executable, "-m", "edgepose.cli", "provision", "--apply", str(bundle), "--root",
                           str(root)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "failed at step hostname" in done.stderr, done.stderr
    site = Site(str(tmp_path / "site"))
    fleet = Fleet(site)
    text = "version: 1\nsensor: {id: cam1}\n"
    agent = ConfigAgent(fleet.endpoint, str(tmp_path / "sensor.yaml"), parse_sensor_config(text), text,
                        lambda config, changed: None, site.security("cam1"),
                        keys.load_public_key(site.public("fleet")), status_interval_s=0.2,
                        provisioning=lambda: provision.read_status(str(root)))
    try:
        deadline = time.monotonic() + 20
        table = {}
        while time.monotonic() < deadline and not (table.get("cam1") or {}).get("provisioning"):
            agent.poll()
            table = fleet.status()
            time.sleep(0.1)
        status = table["cam1"]["provisioning"]
        assert status["state"] == "failed" and status["step"] == "hostname" and status["updated_ns"] > 0
        assert "hosts" in status["error"] and "read-write" in status["fix"]
        code, out, err = fleet.command("status")
        assert code == 0, err
        row = [line for line in out.splitlines() if line.startswith("cam1")][0]
        assert "failed at hostname " + time.strftime("%Y-%m-%d", time.gmtime(status["updated_ns"] / 1e9)) in row
        code, out, _ = fleet.command("status", "--json")
        assert json.loads(out)[0]["provisioning"]["step"] == "hostname"
    finally:
        agent.close()
        fleet.stop()
