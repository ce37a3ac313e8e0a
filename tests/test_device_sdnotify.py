"""sd_notify client against a real Unix datagram socket standing in for systemd."""

import os
import socket
import tempfile
import threading

import pytest
from edgepose.device.sdnotify import Notifier, WatchdogPinger, watchdog_interval_s


@pytest.fixture
def listener():
    """A bound AF_UNIX datagram socket in a short path (sun_path is limited to 108 bytes)."""
    folder = tempfile.mkdtemp(prefix="sdn")
    path = os.path.join(folder, "notify")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(2.0)
    yield sock, path
    sock.close()
    os.unlink(path)
    os.rmdir(folder)


def drain(sock):
    """Every datagram waiting on ``sock`` right now."""
    sock.settimeout(0.0)
    out = []
    try:
        while True:
            out.append(sock.recv(4096).decode())
    except BlockingIOError:
        return out


def test_ready_status_watchdog_datagrams(listener):
    sock, path = listener
    n = Notifier({"NOTIFY_SOCKET": path})
    assert n.enabled
    assert n.ready()
    assert sock.recv(4096) == b"READY=1"
    assert n.ready("warming up")
    assert sock.recv(4096) == b"READY=1\nSTATUS=warming up"
    assert n.status("fps 29.5\nWATCHDOG=1")  # a newline must not smuggle in a second assignment
    assert sock.recv(4096) == b"STATUS=fps 29.5 WATCHDOG=1"
    assert n.watchdog()
    assert sock.recv(4096) == b"WATCHDOG=1"
    assert n.stopping()
    assert sock.recv(4096) == b"STOPPING=1"
    n.close()


def test_abstract_namespace_socket():
    name = f"edgepose-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    try:
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        assert n.ready()
        assert sock.recv(4096) == b"READY=1"
    finally:
        sock.close()


def test_disabled_without_socket_and_failed_send_reported(tmp_path):
    n = Notifier({})
    assert not n.enabled
    assert not n.ready()
    gone = Notifier({"NOTIFY_SOCKET": str(tmp_path / "missing")})
    assert gone.enabled and not gone.watchdog()


def test_watchdog_interval_from_environment():
    assert watchdog_interval_s({}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "10000000"}) == pytest.approx(5.0)
    assert watchdog_interval_s({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": str(os.getpid())}) == 5.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": "1"}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "soon"}) is None


def test_watchdog_pings_only_while_healthy(listener):
    """Healthy for 5 checks, stalled for 10, healthy again: pings stop during the stall and resume."""
    sock, path = listener
    sock.settimeout(0.0)
    received = []  # pings that reached "systemd" before each health check
    done = threading.Event()

    def health():
        received.append(len(drain(sock)) + (received[-1] if received else 0))
        calls = len(received)
        if calls >= 20:
            done.set()
        return calls <= 5 or calls > 15

    pinger = WatchdogPinger(Notifier({"NOTIFY_SOCKET": path}), health, interval_s=0.005)
    with pinger:
        assert done.wait(5.0)
    assert received[:6] == [0, 1, 2, 3, 4, 5]
    assert received[5:16] == [5] * 11  # stalled: not one ping
    assert received[16:20] == [6, 7, 8, 9]
    assert pinger.skipped >= 10


def test_raising_health_check_counts_as_stalled(listener):
    sock, path = listener

    def broken():
        raise RuntimeError("camera thread died")

    pinger = WatchdogPinger(Notifier({"NOTIFY_SOCKET": path}), broken, interval_s=0.01)
    assert not pinger.tick()
    assert drain(sock) == []
    with pytest.raises(ValueError, match="interval_s"):
        WatchdogPinger(Notifier({}), broken, interval_s=0)
