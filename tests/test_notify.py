"""sd_notify over a real AF_UNIX datagram socket bound as NOTIFY_SOCKET; the stalling watchdog."""

from __future__ import annotations

import os
import socket
import threading
import time

import pytest

from station.notify import SystemdNotifier, Watchdog, watchdog_interval


@pytest.fixture
def notify_socket(tmp_path):
    path = tmp_path / "notify.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.settimeout(2.0)
    yield str(path), s
    s.close()


def _recv_all(s, quiet_s=0.05) -> list[str]:
    out = []
    s.settimeout(quiet_s)
    try:
        while True:
            out.append(s.recv(4096).decode())
    except socket.timeout:
        pass
    return out


def test_ready_status_watchdog_stopping_reach_the_socket(notify_socket):
    path, s = notify_socket
    n = SystemdNotifier({"NOTIFY_SOCKET": path})
    assert n.enabled
    assert n.ready(status="idle, homed")
    assert s.recv(4096) == b"READY=1\nSTATUS=idle, homed"
    n.status("scanning P-17: view 12/72\nsecond line")
    assert s.recv(4096) == b"STATUS=scanning P-17: view 12/72 second line"
    n.watchdog()
    assert s.recv(4096) == b"WATCHDOG=1"
    n.extend_timeout(30)
    assert s.recv(4096) == b"EXTEND_TIMEOUT_USEC=30000000"
    n.stopping()
    assert s.recv(4096) == b"STOPPING=1"
    n.close()


def test_abstract_socket_name(notify_socket):
    name = f"station-test-{os.getpid()}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    s.settimeout(2.0)
    try:
        SystemdNotifier({"NOTIFY_SOCKET": "@" + name}).ready()
        assert s.recv(4096) == b"READY=1"
    finally:
        s.close()


def test_no_socket_is_a_quiet_no_op(tmp_path):
    n = SystemdNotifier({})
    assert not n.enabled and n.ready() is False and n.watchdog() is False
    assert n.watchdog_interval() is None
    gone = SystemdNotifier({"NOTIFY_SOCKET": str(tmp_path / "nobody-listens")})
    assert gone.status("x") is False  # logged once, never raised


def test_watchdog_interval_is_half_of_watchdog_usec():
    assert SystemdNotifier({"WATCHDOG_USEC": "10000000"}).watchdog_interval() == 5.0
    pid = str(os.getpid())
    assert SystemdNotifier({"WATCHDOG_USEC": "4000000", "WATCHDOG_PID": pid}).watchdog_interval() == 2.0
    assert SystemdNotifier({"WATCHDOG_USEC": "4000000", "WATCHDOG_PID": "1"}).watchdog_interval() is None
    assert SystemdNotifier({"WATCHDOG_USEC": "soon"}).watchdog_interval() is None
    assert watchdog_interval({"WATCHDOG_USEC": "3000000"}) == 1.5 and watchdog_interval({}) is None


def test_watchdog_pings_while_ticked_and_stops_when_the_loop_stalls(notify_socket):
    path, s = notify_socket
    # WatchdogSec=0.2 s -> ping every 0.1 s, as systemd would set it up
    n = SystemdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000"})
    wd = Watchdog(n)
    assert wd.interval == pytest.approx(0.1) and wd.stale_after_s == pytest.approx(0.2)
    alive = threading.Event()
    alive.set()

    def main_loop():
        while alive.is_set():
            wd.tick()
            time.sleep(0.02)
    loop = threading.Thread(target=main_loop)
    with wd:
        loop.start()
        time.sleep(0.6)
        healthy = _recv_all(s)
        alive.clear()  # the main loop hangs (stuck driver call)
        loop.join()
        time.sleep(0.25)  # the ping already in flight may still go out
        _recv_all(s)
        time.sleep(0.6)
        stalled = _recv_all(s)
        assert wd.missed >= 3
        wd.tick()  # the loop recovers
        time.sleep(0.35)
        recovered = _recv_all(s)
    assert healthy.count("WATCHDOG=1") >= 3
    assert "WATCHDOG=1" not in stalled
    assert recovered.count("WATCHDOG=1") >= 1
