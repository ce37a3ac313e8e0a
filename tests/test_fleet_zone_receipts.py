"""Sender health of a border sensor (several `sender.endpoints`) by the receipts of several backends: the fleet
reads two zone backends and forwards each sensor every backend's receipt, named after it; a config is proved
when the backend of each endpoint took its frames, and rolled back, naming the backend that did not, when one
endpoint goes to a backend outside the fleet's (though that one took every frame) or to a zone backend that is
down. Real processes: fleet
serve, the sensor app (restarted as systemd would), test backends with their receipts."""
import pytest
from edgepose.device.config_agent import read_trial
from helpers_fleet import Backend, Fleet, Site, sensor_yaml, stop_process, write_images
from test_fleet_repair import Systemd, until_row
from test_fleet_sensor import push, variant

pytestmark = pytest.mark.long_file   # tests/conftest.py: its file starts first in the parallel run


def test_a_border_sensor_is_healthy_when_each_zone_backend_confirms_and_rolled_back_naming_the_one_that_did_not(
        tmp_path):
    site = Site(str(tmp_path))
    zone_a, zone_b, elsewhere = Backend(site), Backend(site), Backend(site)
    fleet = Fleet(site, backend=[zone_a, zone_b])
    running = [zone_a, zone_b, elsewhere]
    config = tmp_path / "sensor" / "sensor.yaml"
    config.parent.mkdir()
    config.write_text(sensor_yaml(site, fleet, zone_a, write_images(str(tmp_path / "frames"), 20000)))
    systemd = Systemd(config)

    def frames_of(backend):
        return "tcp://127.0.0.1:%d" % backend.frames_port

    def proved(version):
        """Its trial ended healthy: the last known good on disk, no trial left."""
        good = config.parent / "sensor.yaml.good"
        return read_trial(str(config)) is None and "version: %d" % version in good.read_text()

    def acked(version):
        return lambda row: (row.get("last_ack") or {}).get("version") == version

    try:
        # One endpoint, two backends read: the one it sends to confirms.
        until_row(fleet, systemd, lambda row: row.get("version") == 1 and (row.get("received_fps") or 0) > 0)
        both = variant(config, sender={"endpoints": [frames_of(zone_a), frames_of(zone_b)]})
        assert push(fleet, tmp_path, both)[0] == 0
        row = until_row(fleet, systemd, lambda row: acked(2)(row) and row.get("version") == 2
                        and row["last_ack"]["result"] == "APPLIED" and proved(2), timeout=90)
        assert any(f.config_version == 2 for f in zone_a.frames) and any(f.config_version == 2 for f in zone_b.frames)
        until_row(fleet, systemd, lambda row: (row.get("received_fps") or 0) > 0)   # the lower of the two rates
        # The second endpoint goes to a backend the fleet does not read: zone B never confirms version 3.
        away = variant(config, sender={"endpoints": [frames_of(zone_a), frames_of(elsewhere)]})
        assert push(fleet, tmp_path, away)[0] == 0
        row = until_row(fleet, systemd, lambda row: acked(3)(row) and row["last_ack"]["result"] == "ROLLED_BACK"
                        and row.get("version") == 2, timeout=90)
        error = row["last_ack"]["error"]
        assert ("version 3 sent no frame the backends took from each of its 2 sender endpoints (taken by "
                "tcp://127.0.0.1:%d; not by tcp://127.0.0.1:%d) within 5 s" % (
                    zone_a.skeletons_port, zone_b.skeletons_port)) in error, error
        assert any(f.config_version == 3 for f in elsewhere.frames)   # its socket delivered, elsewhere
        assert any(f.config_version == 3 for f in zone_a.frames)
        # Zone B down: the fleet forwards it as a backend that took nothing, so its absence is not mistaken
        # for a fleet that reads one backend only.
        zone_b.close()
        running.remove(zone_b)
        swapped = variant(config, sender={"endpoints": [frames_of(zone_b), frames_of(zone_a)]})  # a new process
        assert push(fleet, tmp_path, swapped)[0] == 0
        row = until_row(fleet, systemd, lambda row: acked(4)(row) and row["last_ack"]["result"] == "ROLLED_BACK",
                        timeout=90)
        assert "(taken by tcp://127.0.0.1:%d; not by tcp://127.0.0.1:%d)" % (
            zone_a.skeletons_port, zone_b.skeletons_port) in row["last_ack"]["error"], row["last_ack"]["error"]
        until_row(fleet, systemd, lambda row: (row.get("received_fps") or 0) > 0)   # zone A's, B being silent
    finally:
        print(stop_process(systemd.process)[1][-4000:])
        fleet.stop()
        for backend in running:
            backend.close()
