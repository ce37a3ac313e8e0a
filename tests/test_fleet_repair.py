"""A dead `sender.endpoint` is repairable remotely, judged by the backend's receipts as deployed (`fleet serve`
reads its backend's receipts by default): pushed, it fails its trial by receipt and the last known good comes
back; a repair push is proved by the frames the backend takes. Real processes: `edgepose backend run` (CURVE),
`fleet serve`, the sensor app, which the test restarts as systemd would (Restart=on-failure, `device run`'s
`begin_boot` before each start). Also the variant where the repair reaches the sensor while the dead one is
still on trial (the test backend of helpers_fleet)."""
import time

import pytest
from edgepose.device.config_agent import begin_boot
from helpers_backend_process import BackendProcess
from helpers_fleet import Backend, Fleet, Site, free_port, sensor_yaml, start_sensor, stop_process, write_images
from test_fleet_sensor import push, variant

pytestmark = pytest.mark.long_file   # tests/conftest.py: its file starts first in the parallel run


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


# The backend's first start on a machine compiles its kernels (about 40 s; minutes on a loaded machine).
@pytest.mark.timeout(600)
def test_a_dead_endpoint_fails_its_trial_by_receipt_and_the_repair_is_proved_by_receipt(tmp_path):
    site = Site(str(tmp_path))
    backend = BackendProcess(site)
    fleet = Fleet(site, backend=backend)
    config, systemd = sensor_under_systemd(site, fleet, backend, tmp_path)
    try:
        def until(predicate, timeout=60.0):
            return until_row(fleet, systemd, predicate, timeout)

        until(lambda row: row.get("version") == 1 and row.get("received_version") == 1
              and row.get("health_by") == "receipt")
        assert fleet.reply()["backend"]["state"] == "receipts"
        dead = "tcp://127.0.0.1:%d" % free_port()
        assert push(fleet, tmp_path, variant(config, sender={"endpoint": dead}))[0] == 0
        row = until(lambda row: (row.get("last_ack") or {}).get("version") == 2
                    and row["last_ack"]["result"] == "ROLLED_BACK" and row.get("version") == 1, timeout=90)
        assert "version 2 sent no frame the backend took within 5 s" in row["last_ack"]["error"]
        assert systemd.starts == 3  # v1, v2 on trial, v1 back
        assert "version: 1\n" in (config.parent / "sensor.yaml.good").read_text()
        # The repair: the backend's endpoint, with another queue length (a restart-class change: on trial too).
        assert push(fleet, tmp_path, variant(config, sender={"sndhwm": 8}))[0] == 0
        row = until(lambda row: row.get("version") == 3 and _proved(config) and row.get("received_version") == 3,
                    timeout=90)
        assert row["last_ack"] == {"version": 3, "result": "APPLIED", "error": ""}
        assert row["health_by"] == "receipt" and systemd.starts == 4
    finally:
        print(stop_process(systemd.process)[1][-4000:])
        fleet.stop()
        print(backend.stop()[-3000:])


def test_a_repair_reaching_the_sensor_while_the_dead_endpoint_is_on_trial(tmp_path):
    site = Site(str(tmp_path))
    backend = Backend(site)
    fleet = Fleet(site, backend=backend)
    config, systemd = sensor_under_systemd(site, fleet, backend, tmp_path)
    good = variant(config)
    try:
        def until(predicate, timeout=60.0):
            return until_row(fleet, systemd, predicate, timeout)

        until(lambda row: row.get("online") and row.get("version") == 1 and row.get("health_by") == "receipt")
        dead = "tcp://127.0.0.1:%d" % free_port()
        assert push(fleet, tmp_path, variant(config, sender={"endpoint": dead}))[0] == 0
        until(lambda row: row.get("version") == 2 and systemd.starts == 2)  # the dead endpoint runs, on trial
        seen = len(backend.frames)
        assert push(fleet, tmp_path, good)[0] == 0  # the repair: the backend's endpoint again
        # The repair ends proven: on disk as the last known good, running, its frames arriving.
        row = until(lambda row: row.get("version") == 3 and _proved(config)
                    and any(f.config_version == 3 for f in backend.frames[seen:]))
        assert row["last_ack"]["result"] == "APPLIED", row["last_ack"]
        assert row["received_version"] == 3
        assert not any(f.config_version == 2 for f in backend.frames)  # nothing ever came from the dead one
    finally:
        print(stop_process(systemd.process)[1][-4000:])
        fleet.stop()
        backend.close()


def sensor_under_systemd(site, fleet, backend, tmp_path):
    """cam1's config (sending to `backend`, configured by `fleet`) and the sensor started on it: (path, Systemd)."""
    config = tmp_path / "sensor" / "sensor.yaml"
    config.parent.mkdir()
    config.write_text(sensor_yaml(site, fleet, backend, write_images(str(tmp_path / "frames"), 20000)))
    return config, Systemd(config)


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
    """The last push became the last known good (its trial ended healthy)."""
    from edgepose.device.config_agent import read_trial

    return read_trial(str(config)) is None and "version: 3" in (config.parent / "sensor.yaml.good").read_text()
