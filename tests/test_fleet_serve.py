"""`edgepose fleet serve` on its own: desired configs survive a restart (state folder), and garbage from an
allowed sensor or operator is dropped with a reason while the service keeps answering."""
import json

import zmq
from edgepose.device.config_agent import HELLO
from edgepose.proto import edgepose_pb2 as pb
from edgepose.proto import keys, security
from helpers_fleet import Fleet, Site


def test_desired_configs_survive_a_restart_and_are_offered_when_the_sensor_comes(tmp_path):
    site = Site(str(tmp_path))
    fleet = Fleet(site)
    (tmp_path / "cam1.yaml").write_text("detector: {period_s: 2.0}\n")
    try:
        code, out, err = fleet.command("push", "--sensor", "cam1", str(tmp_path / "cam1.yaml"), "--json")
        assert code == 0, err
        assert json.loads(out)["version"] == 1  # the fleet has not heard of cam1 yet
        code, _, err = fleet.command("rollback", "--sensor", "cam1")
        assert code == 2 and "no earlier applied config" in err
    finally:
        fleet.stop()
    fleet = Fleet(site, ports=(fleet.port, fleet.admin_port))
    context = zmq.Context()
    try:
        row = fleet.status()["cam1"]
        assert (row["online"], row["version"], row["desired_version"], row["last_ack"]) == (False, None, 1, None)
        dealer = context.socket(zmq.DEALER)
        dealer.setsockopt(zmq.LINGER, 0)
        security.secure_client(dealer, site.security("cam1"), keys.load_public_key(site.public("fleet")))
        dealer.connect(fleet.endpoint)
        dealer.send_multipart([HELLO, pb.SensorHello(sensor_id="cam1", config_version=1).SerializeToString()])
        # The sensor runs version 1 already (from provisioning): the pushed config is renumbered above it.
        table = fleet.wait_for(lambda table: table["cam1"]["online"] and table["cam1"]["desired_version"] == 2)
        assert table["cam1"]["version"] == 1
        assert dealer.poll(5000)
        kind, payload = dealer.recv_multipart()
        offer = pb.ConfigOffer()
        offer.ParseFromString(payload)
        assert kind == b"offer" and (offer.sensor_id, offer.version) == ("cam1", 2)
        assert "period_s: 2.0" in offer.yaml and "id: cam1" in offer.yaml
        # The sensor applied it but its ack was lost (a dropped link): its next hello tells the fleet.
        dealer.send_multipart([HELLO, pb.SensorHello(sensor_id="cam1", config_version=2,
                                                     config_sha256=offer.sha256).SerializeToString()])
        fleet.wait_for(lambda table: (table["cam1"]["last_ack"] or {}).get("result") == "APPLIED")
    finally:
        context.destroy(linger=0)
        fleet.stop()


def test_garbage_is_dropped_and_the_fleet_keeps_serving(tmp_path):
    site = Site(str(tmp_path))
    fleet = Fleet(site)
    context = zmq.Context()
    try:
        dealer = context.socket(zmq.DEALER)
        dealer.setsockopt(zmq.LINGER, 0)
        security.secure_client(dealer, site.security("cam1"), keys.load_public_key(site.public("fleet")))
        dealer.connect(fleet.endpoint)
        for parts in ([b"hello", b"\xff\xfe\xfd"], [b"what", b""], [b"one"], [b"ack", b"\x08" * 70000]):
            dealer.send_multipart(parts)
        req = context.socket(zmq.REQ)
        req.setsockopt(zmq.LINGER, 0)
        admin = security.load_security("curve", site.state + "/keys/admin.key_secret", "operator")
        security.secure_client(req, admin, keys.load_public_key(site.public("fleet")))
        req.connect(fleet.admin_endpoint)
        for request in (b"not json", b'["push"]', b'{"cmd": "reboot"}', b'{"cmd": "push", "sensor": "cam1"}'):
            req.send(request)
            assert req.poll(5000)
            reply = json.loads(req.recv())
            assert reply["ok"] is False and reply["error"]
        fleet.wait_log("fleet message dropped (1 so far): hello does not decode")
        assert fleet.process.poll() is None and fleet.status() == {}
    finally:
        context.destroy(linger=0)
        fleet.stop()


def test_versions_past_the_wire_are_refused_and_a_sensor_at_the_top_does_not_crash_the_fleet(tmp_path):
    site = Site(str(tmp_path))
    fleet = Fleet(site)
    (tmp_path / "big.yaml").write_text("version: 4294967296\n")
    (tmp_path / "all.yaml").write_text("detector: {period_s: 2.0}\n")
    context = zmq.Context()
    try:
        code, _, err = fleet.command("push", "--all", str(tmp_path / "big.yaml"))
        assert code == 2 and "4294967295" in err
        code, _, err = fleet.command("push", "--all", str(tmp_path / "all.yaml"))
        assert code == 0, err
        dealer = context.socket(zmq.DEALER)
        dealer.setsockopt(zmq.LINGER, 0)
        security.secure_client(dealer, site.security("cam1"), keys.load_public_key(site.public("fleet")))
        dealer.connect(fleet.endpoint)
        dealer.send_multipart([HELLO, pb.SensorHello(sensor_id="cam1", config_version=2 ** 32 - 1).SerializeToString()])
        fleet.wait_for(lambda table: "cam1" in table and table["cam1"]["online"])
        fleet.wait_log("no config can be offered above it")
        assert fleet.process.poll() is None
    finally:
        context.destroy(linger=0)
        fleet.stop()
