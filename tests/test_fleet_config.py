"""The fleet's own config: the backend's receipts are the default evidence of sender health. `fleet serve` reads
them from the backend named in fleet.yaml (or the one on its host); without the backend's public key it does not
start (the error says where to put it, or how to do without); a configured backend that sends nothing shows as
SILENT in `fleet status` with the reason (nothing listens, the fleet's key refused), and becomes "receipts" once
fixed, without a restart; `edgepose provision` writes the fleet.yaml of the site."""
import os
import threading
import time

import pytest
import yaml
from edgepose.fleet.config import DEFAULT_BACKEND_ENDPOINT, FleetConfigError, load_fleet_config
from edgepose.fleet.server import FleetServer
from edgepose.proto import keys, security
from helpers_fleet import Backend, Fleet, Site, cli, free_port

WAIT_S = 20.0


def fleet_yaml(tmp_path, **backend):
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump({"backend": backend}))
    return str(path)


def test_defaults_read_the_backend_on_this_host(tmp_path):
    config = load_fleet_config(None, str(tmp_path / "state"))["backend"]
    assert config["endpoint"] == DEFAULT_BACKEND_ENDPOINT == "tcp://127.0.0.1:5557"
    assert config["public_key"] == str(tmp_path / "state" / "keys" / "backend.key")
    path = fleet_yaml(tmp_path, endpoint="tcp://10.0.0.2:5557", public_key="keys/b.key")
    config = load_fleet_config(path, "/state")["backend"]
    assert config["public_key"] == str(tmp_path / "keys" / "b.key") and config["receipts_timeout_s"] == 5.0
    assert load_fleet_config(fleet_yaml(tmp_path, endpoint=None), "/state")["backend"]["endpoint"] is None


@pytest.mark.parametrize("backend, message", [
    ({"endpoint": "10.0.0.2:5557"}, "backend.endpoint '10.0.0.2:5557' is not a ZeroMQ endpoint"),
    ({"endpoint": "tcp://h:1", "receipts_timeout_s": 0}, "receipts_timeout_s 0 must be seconds in (0, 3600]"),
    ({"endpoint": "tcp://h:1", "public_key": ""}, "backend.public_key ''"),
    ({"endpoint": "tcp://h:1", "port": 5}, "unknown key(s) port in backend"),
])
def test_a_bad_fleet_config_is_refused_with_the_key_and_the_fix(tmp_path, backend, message):
    with pytest.raises(FleetConfigError, match=message.replace("(", r"\(").replace(")", r"\)").replace(".", r"\.")):
        load_fleet_config(fleet_yaml(tmp_path, **backend), "/state")
    with pytest.raises(FleetConfigError, match="cannot read it"):
        load_fleet_config(str(tmp_path / "missing.yaml"), "/state")


def test_serve_without_the_backends_key_does_not_start_and_says_how_to_fix_it(tmp_path):
    site = Site(str(tmp_path))
    code, _, err = cli("fleet", "serve", "--state", site.state, "--endpoint", "tcp://127.0.0.1:%d" % free_port(),
                       "--admin-endpoint", "tcp://127.0.0.1:%d" % free_port())
    assert code == 2
    assert os.path.join(site.state, "keys", "backend.key") in err and "tcp://127.0.0.1:5557" in err
    assert "--backend none" in err


def test_serve_names_an_allow_list_that_is_a_file_as_a_file(tmp_path):
    """--allowed-keys pointing at a file was reported as a folder that 'does not exist'."""
    site = Site(str(tmp_path))
    (tmp_path / "keys.txt").write_text("")
    for given, why in ((tmp_path / "keys.txt", "is a file, not a folder"), (tmp_path / "nowhere", "does not exist")):
        code, _, err = cli("fleet", "serve", "--state", site.state, "--allowed-keys", given, "--backend", "none",
                           "--endpoint", "tcp://127.0.0.1:%d" % free_port(),
                           "--admin-endpoint", "tcp://127.0.0.1:%d" % free_port())
        assert code == 2 and err.strip().splitlines() == [
            "edgepose: error: allow-list folder %s %s: create %s and %s with the clients' NAME.key files "
            "(`edgepose keys allow ROLE NAME KEY --dir %s`)" % (given, why, given / "sensors", given / "admins", given)]


def test_a_backend_that_refuses_the_fleet_shows_silent_until_its_key_is_filed(tmp_path):
    site = Site(str(tmp_path))
    os.remove(os.path.join(site.backend_allowed("consumers"), "fleet.key"))  # the backend does not know the fleet
    backend = Backend(site)
    config = fleet_yaml(tmp_path, endpoint="tcp://127.0.0.1:%d" % backend.skeletons_port,
                        public_key=site.public("backend"), receipts_timeout_s=1.0)
    fleet = Fleet(site, config=config)
    try:
        state = wait_backend(fleet, lambda b: b["state"] == "silent" and "handshake failed" in b["detail"])
        assert "allowed_keys_dir/consumers/" in state["detail"]
        code, out, _ = fleet.command("status")
        assert code == 0 and "sender health: backend at tcp://127.0.0.1:%d SILENT" % backend.skeletons_port in out
        wait_backend(fleet, lambda b: any("backend tcp://127.0.0.1:%d: silent" % backend.skeletons_port in line
                                          for line in fleet.log))  # and its log says so
        code, _, err = cli("keys", "allow", "consumers", "fleet", site.public("fleet"), "--dir", site.backend_allowed())
        assert code == 0, err
        wait_backend(fleet, lambda b: b["state"] == "receipts")  # the fleet's socket healed; no restart
        code, out, _ = fleet.command("status")
        assert "sender health: by the receipts of the backend at" in out
    finally:
        fleet.stop()
        backend.close()


def test_a_backend_endpoint_where_nothing_listens_shows_silent_and_off_says_so(tmp_path):
    site = Site(str(tmp_path))
    fleet_sec = security.load_security(security.CURVE, os.path.join(site.state, "keys", "fleet.key_secret"), "fleet")
    dead = "tcp://127.0.0.1:%d" % free_port()
    server = FleetServer(site.state, "tcp://127.0.0.1:*", "tcp://127.0.0.1:*", fleet_sec, backend_endpoints=[dead],
                         backend_key=keys.load_public_key(site.public("backend")), receipts_timeout_s=0.5)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline and "nothing listens" not in server.status()["backend"]["detail"]:
            time.sleep(0.05)
        state = server.status()["backend"]
        assert state["state"] == "silent" and state["endpoint"] == dead and "nothing listens" in state["detail"]
    finally:
        server.stop.set()
        thread.join()
        server.close()
    server = FleetServer(site.state, "tcp://127.0.0.1:*", "tcp://127.0.0.1:*", fleet_sec)
    try:
        state = server.status()["backend"]
        assert state["state"] == "off" and "its own socket" in state["detail"]
    finally:
        server.close()


def test_provision_writes_the_fleet_config_of_the_site(tmp_path):
    keys.generate_keypair("backend", str(tmp_path / "keys"))
    keys.generate_keypair("fleet", str(tmp_path / "keys"))
    inventory = tmp_path / "boards.yaml"
    inventory.write_text(yaml.safe_dump({
        "backend": {"host": "10.0.0.2", "public_key": "keys/backend.key"}, "fleet": {"public_key": "keys/fleet.key"},
        "boards": [{"sensor_id": "cam1", "camera": {"size": [640, 480], "K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]]}}]}))
    code, out, err = cli("provision", "--inventory", inventory, "--out", tmp_path / "out")
    assert code == 0, err
    assert "/etc/edgepose/fleet.yaml" in out
    config = load_fleet_config(str(tmp_path / "out" / "fleet" / "fleet.yaml"), "/var/lib/edgepose-fleet")["backend"]
    assert config["endpoint"] == "tcp://10.0.0.2:5557"
    assert config["public_key"] == "/var/lib/edgepose-fleet/keys/backend.key"
    assert keys.load_public_key(str(tmp_path / "out" / "fleet" / "backend.key")) == \
        keys.load_public_key(str(tmp_path / "keys" / "backend.key"))


def test_the_packaged_unit_and_example_carry_the_fleet_config():
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with open(os.path.join(here, "systemd", "edgepose-fleet.service")) as unit:
        assert "--config /etc/edgepose/fleet.yaml" in unit.read()
    assert load_fleet_config(os.path.join(here, "configs", "fleet.example.yaml"), "/state")["backend"] == {
        "endpoint": DEFAULT_BACKEND_ENDPOINT, "public_key": "/var/lib/edgepose-fleet/keys/backend.key",
        "receipts_timeout_s": 5.0}


def wait_backend(fleet, predicate):
    deadline = time.monotonic() + WAIT_S
    state = None
    while time.monotonic() < deadline:
        state = fleet.reply()["backend"]
        if predicate(state):
            return state
        time.sleep(0.1)
    raise AssertionError("the fleet's backend state never matched: %s\n%s" % (state, "".join(fleet.log[-20:])))
