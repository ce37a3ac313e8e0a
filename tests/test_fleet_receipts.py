"""Sender health by the backend's receipt: the fleet reads which frames its backend took (per sensor and config
version) and forwards each sensor its receipt, so a config whose frames go to another endpoint that takes them
(a second backend) is rolled back, though the sensor's own socket delivered every frame; `fleet status` shows
the rate the backend takes. Real processes: fleet serve, the sensor app (restarted as systemd would)."""
from helpers_fleet import Backend, Fleet, Site, stop_process
from test_fleet_repair import sensor_under_systemd, until_row
from test_fleet_sensor import push, variant


def test_a_config_whose_frames_miss_the_backend_is_rolled_back_by_its_receipt(tmp_path):
    site = Site(str(tmp_path))
    backend, elsewhere = Backend(site), Backend(site)  # the fleet's backend, and another that takes frames too
    fleet = Fleet(site, backend=backend)
    config, systemd = sensor_under_systemd(site, fleet, backend, tmp_path)
    try:
        row = until_row(fleet, systemd, lambda row: row.get("version") == 1 and (row.get("received_fps") or 0) > 0)
        code, out, _ = fleet.command("status")
        assert code == 0 and "rx fps" in out
        away = variant(config, sender={"endpoint": "tcp://127.0.0.1:%d" % elsewhere.frames_port})
        assert push(fleet, tmp_path, away)[0] == 0
        row = until_row(fleet, systemd, lambda row: (row.get("last_ack") or {}).get("version") == 2
                        and row["last_ack"]["result"] == "ROLLED_BACK" and row.get("version") == 1, timeout=90)
        assert "version 2 sent no frame the backend took within 5 s" in row["last_ack"]["error"]
        assert any(f.config_version == 2 for f in elsewhere.frames)  # its socket delivered, elsewhere
        assert not any(f.config_version == 2 for f in backend.frames)
    finally:
        print(stop_process(systemd.process)[1][-4000:])
        fleet.stop()
        backend.close()
        elsewhere.close()
