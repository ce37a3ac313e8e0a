"""A dead `sender.endpoint` is repairable remotely: pushed, it sends nothing; a repair push (the backend's endpoint
again) is APPLIED and its frames arrive, whether it reaches the sensor while the dead one is still on trial or
after that one was rolled back. The sensor is a real process; the test restarts it as systemd would
(Restart=on-failure, `device run`'s `begin_boot` before each start)."""
import time

from edgepose.device.config_agent import begin_boot
from helpers_fleet import Backend, Fleet, Site, free_port, sensor_yaml, start_sensor, stop_process, write_images
from test_fleet_sensor import push, variant


class Systemd:
    """Starts the sensor again (after `begin_boot`) whenever it exits asking for a restart."""

    def __init__(self, config):
        self.config, self.starts = str(config), 0
        self.process = None
        self.start()

    def start(self):
        begin_boot(self.config)
        self.process, self.starts = start_sensor(self.config), self.starts + 1

    def tend(self):
        if self.process.poll() is not None:
            assert self.process.returncode == 3, stop_process(self.process)[1][-3000:]
            self.start()


def test_a_dead_sender_endpoint_is_repaired_by_a_push(tmp_path):
    site = Site(str(tmp_path))
    fleet = Fleet(site)
    backend = Backend(site)
    config = tmp_path / "sensor" / "sensor.yaml"
    config.parent.mkdir()
    config.write_text(sensor_yaml(site, fleet, backend, write_images(str(tmp_path / "frames"), 20000)))
    good = variant(config)
    systemd = Systemd(config)
    try:
        def until(predicate, timeout=60.0):
            return until_row(fleet, systemd, predicate, timeout)

        until(lambda row: row.get("online") and row.get("version") == 1)
        dead = "tcp://127.0.0.1:%d" % free_port()
        assert push(fleet, tmp_path, variant(config, sender={"endpoint": dead}))[0] == 0
        until(lambda row: row.get("version") == 2 and systemd.starts == 2)  # the dead endpoint runs, on trial
        seen = len(backend.frames)
        assert push(fleet, tmp_path, good)[0] == 0  # the repair: the backend's endpoint again
        # The repair ends proven: on disk as the last known good, running, its frames arriving.
        row = until(lambda row: row.get("version") == 3 and _proved(config)
                    and any(f.config_version == 3 for f in backend.frames[seen:]))
        assert row["last_ack"]["result"] == "APPLIED", row["last_ack"]
        assert any(f.config_version == 3 for f in backend.frames[seen:])
        assert not any(f.config_version == 2 for f in backend.frames)  # nothing ever came from the dead one
    finally:
        print(stop_process(systemd.process)[1][-4000:])
        fleet.stop()
        backend.close()


def until_row(fleet, systemd, predicate, timeout=60.0):
    """The fleet's status row of cam1 once `predicate(row)` holds (restarting the sensor meanwhile), else fail."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        systemd.tend()
        table = fleet.status()
        if predicate(table.get("cam1") or {}):
            return table["cam1"]
        time.sleep(0.2)
    raise AssertionError("never: %s\n%s" % (fleet.status(), "".join(fleet.log[-20:])))


def _proved(config):
    """The repair became the last known good (its trial ended healthy)."""
    from edgepose.device.config_agent import read_trial

    return read_trial(str(config)) is None and "version: 3" in (config.parent / "sensor.yaml.good").read_text()
