"""The daemon under systemd's notify protocol: READY, STATUS and WATCHDOG on NOTIFY_SOCKET."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import yaml

from e2e_rig import PROFILE, REPO, STATION


def test_daemon_sends_ready_status_watchdog_and_stops_cleanly(tmp_path):
    doc = yaml.safe_load(STATION.read_text())
    for cam in doc["station"]["cameras"]:
        cam["width"], cam["height"] = 320, 229
    station = tmp_path / "station.yaml"
    station.write_text(yaml.safe_dump(doc))
    addr = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(addr)
    sock.settimeout(0.5)
    env = dict(os.environ, NOTIFY_SOCKET=addr, WATCHDOG_USEC="400000")  # no WATCHDOG_PID: any pid
    p = subprocess.Popen([sys.executable, "-m", "station.cli", "run", "--sim", "--station", str(station),
                          "--profile", str(PROFILE), "--data-dir", str(tmp_path / "data"),
                          "--socket", str(tmp_path / "station.sock")],
                         cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    got: list[str] = []
    try:
        end = time.monotonic() + 90
        while time.monotonic() < end:
            try:
                got += sock.recv(4096).decode().splitlines()
            except socket.timeout:
                pass
            if "READY=1" in got and got.count("WATCHDOG=1") >= 3:
                break
        p.send_signal(signal.SIGTERM)
        out, _ = p.communicate(timeout=30)
        try:
            while True:
                got += sock.recv(4096).decode().splitlines()
        except socket.timeout:
            pass
    finally:
        if p.poll() is None:
            p.kill()
        sock.close()
    assert "READY=1" in got, got
    assert any(g.startswith("STATUS=idle") for g in got), got
    assert got.count("WATCHDOG=1") >= 3, got
    assert "STOPPING=1" in got, got
    assert p.returncode == 0, out
