"""The sensor's clock check against a fake `chronyc` on PATH: a real executable printing chrony's real
`chronyc -c tracking` CSV (synced, unsynced, daemon down), one answer per call."""

import os
import socket
import sys
import textwrap

import pytest
from edgepose.device.clock import ClockWatch
from edgepose.proto.config import parse_sensor_config

# chronyc -c tracking of a board synced to the backend 10.0.0.2, and of a chronyd just started.
SYNCED = ("C0A80002,10.0.0.2,3,1766498000.123456789,0.000012345,-0.000003456,0.000021000,-14.224,0.002,"
          "0.031,0.000512345,0.000123456,64.4,Normal")
FAR = SYNCED.replace(",0.000012345,", ",-0.020000000,")
UNSYNCED = ("00000000,,0,0.000000000,0.000000000,0.000000000,0.000000000,0.000,0.000,0.000,1.000000000,"
            "1.000000000,0.0,Not synchronised")
DOWN = "506 Cannot talk to daemon"


@pytest.fixture
def chronyc(tmp_path, monkeypatch):
    """`answers(*lines, first_delay_s=0)` installs a fake chronyc answering the n-th call with the n-th line
    (the last one repeats; DOWN exits 1 on stderr), the first one after `first_delay_s`; returns the file
    counting the calls."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    monkeypatch.setenv("PATH", str(bin_dir) + os.pathsep + os.environ["PATH"])
    calls = tmp_path / "calls"

    def answers(*lines, first_delay_s=0):
        script = bin_dir / "chronyc"
        script.write_text(textwrap.dedent(f"""\
            #!{sys.executable}
            import sys
            import time
            assert sys.argv[1:] == ["-c", "tracking"], sys.argv
            try:
                n = int(open({str(calls)!r}).read())
            except OSError:
                n = 0
            open({str(calls)!r}, "w").write(str(n + 1))
            time.sleep({first_delay_s!r} if n == 0 else 0)
            line = {list(lines)!r}[min(n, {len(lines) - 1})]
            if line.startswith("506 "):
                sys.stderr.write(line + "\\n")
                sys.exit(1)
            print(line)
            """))
        script.chmod(0o755)
        return calls
    return answers


def count(calls):
    return int(calls.read_text())


def test_synced_clock_needs_one_look(chronyc):
    calls = chronyc(SYNCED)
    reports = []
    state = ClockWatch(wait_sync_s=30).wait_for_sync(reports.append)
    assert state.synced and state.source == "10.0.0.2" and state.offset_ms == pytest.approx(0.012345)
    assert count(calls) == 1 and reports == []
    assert "clock synced to 10.0.0.2" in state.describe()


def test_waits_until_chrony_reports_sync(chronyc):
    calls = chronyc(UNSYNCED, UNSYNCED, SYNCED)
    reports = []
    state = ClockWatch(wait_sync_s=60, poll_s=0.01).wait_for_sync(reports.append)
    assert state.synced and count(calls) == 3
    assert len(reports) == 2 and all("waiting up to 60s" in r and "NOT synced" in r for r in reports)


def test_a_slow_first_answer_does_not_use_up_the_wait(chronyc):
    """The wait counts from chrony's first answer: a chronyc that takes longer than the whole wait to answer
    (a loaded board) still gets the wait reported and a second look."""
    calls = chronyc(UNSYNCED, SYNCED, first_delay_s=0.5)
    reports = []
    state = ClockWatch(wait_sync_s=0.2, poll_s=0.01).wait_for_sync(reports.append)
    assert state.synced and count(calls) == 2
    assert len(reports) == 1 and "waiting up to 0.2s" in reports[0]


def test_the_wait_is_bounded_and_unsynced_frames_are_counted(chronyc):
    chronyc(UNSYNCED)
    watch = ClockWatch(wait_sync_s=0.2, poll_s=0.05)
    state = watch.wait_for_sync()
    assert not state.synced and "no synchronised source" in state.problem
    for _ in range(3):
        watch.frame_stamped()
    chronyc(SYNCED)  # chrony synchronises while running: from the next reading on, frames are not counted
    assert watch.refresh().synced
    watch.frame_stamped()
    assert watch.unsynced_frames == 3


def test_zero_disables_the_wait(chronyc):
    calls = chronyc(UNSYNCED, SYNCED)
    state = ClockWatch(wait_sync_s=0).wait_for_sync()
    assert not state.synced and count(calls) == 1


@pytest.mark.parametrize("answer, problem", [(DOWN, "chronyc exit 1: 506 Cannot talk to daemon"),
                                             (FAR, "offset beyond clock.max_offset_ms 5"),
                                             ("garbage", "expected 14 CSV fields")])
def test_an_unusable_answer_reads_as_unsynced(chronyc, answer, problem):
    chronyc(answer)
    state = ClockWatch(wait_sync_s=0, max_offset_ms=5).refresh()
    assert not state.synced and problem in state.problem


def test_no_chronyc_reads_as_unsynced(tmp_path):
    state = ClockWatch(wait_sync_s=0, chronyc=str(tmp_path / "absent")).refresh()
    assert not state.synced and state.problem.startswith("cannot run")


def test_sensor_waits_reports_status_and_flags_frames(chronyc, tmp_path, monkeypatch):
    """The sensor app with a live source: the wait shows in systemd's STATUS, every frame stamped while
    chrony says unsynced is counted, and the final counters carry the clock state."""
    from edgepose.device.app import sensor_from_config
    from edgepose.device.sources import ImageFolderReader, LatestFrameSource
    from helpers_devapp import write_images
    from test_device_app import FixedDetector, GaussianPose

    chronyc(UNSYNCED)
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp_path / "notify"))
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "notify"))
    sink = socket.socket()
    sink.bind(("127.0.0.1", 0))
    config = parse_sensor_config(textwrap.dedent(f"""
        sensor: {{id: cam7}}
        sender: {{endpoint: "tcp://127.0.0.1:{sink.getsockname()[1]}", linger_ms: 0}}
        feedback: {{enabled: false}}
        clock: {{wait_sync_s: 0.3}}
        logging: {{interval_s: 0.05}}
        security: {{mode: plain}}
        """), "test config")
    folder = write_images(str(tmp_path / "images"), 4)
    frames = LatestFrameSource(lambda: ImageFolderReader(folder, None), live=True, name="fake camera",
                               wait_for_consumer=True).start()
    final = sensor_from_config(config, stages=lambda: (FixedDetector(), GaussianPose(), 7), frames=frames,
                               max_frames=6)
    notify.setblocking(False)
    statuses = []
    while True:
        try:
            statuses.append(notify.recv(4096).decode())
        except BlockingIOError:
            break
    assert final["frames"] == 6 and final["unsynced_frames"] == 6 and final["clock_synced"] is False
    assert any("STATUS=waiting up to 0.3s for the clock: clock NOT synced" in s for s in statuses)
    assert any(s.startswith("READY=1") for s in statuses)
