"""`station sim --socket`: every simulated device on consecutive TCP ports, reachable
with the station's real drivers through socket:// URLs (as profiles/station-sim.yaml
expects)."""

import signal
import subprocess
import sys
import time

import pytest

from station.clock import RealClock
from station.hardware.panel import SerialFrontPanel


def test_panel_is_served_over_tcp_next_to_the_turntable():
    proc = subprocess.Popen([sys.executable, "-m", "station.cli", "sim", "--socket", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        lines = [proc.stdout.readline().strip() for _ in range(2)]
        assert lines[0].startswith("turntable: socket://127.0.0.1:"), lines
        assert lines[1].startswith("panel: socket://127.0.0.1:"), lines
        panel = SerialFrontPanel(lines[1].split(": ", 1)[1], RealClock())
        panel.open()
        try:
            deadline = time.monotonic() + 5.0
            while panel.hello is None and time.monotonic() < deadline:
                panel.poll_keys()
                time.sleep(0.05)
            # the panel's HELLO (sent at start, repeated by heartbeats) crossed the bridge
            assert panel.connected, panel.stats
            panel.show(["station sim", "over TCP"])
            assert panel.poll_keys() == []
        finally:
            panel.close()
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0


def test_keys_pressed_through_the_panel_control_port_reach_the_station_once():
    """An integrator's view: `station sim` plays the panel; its control port presses keys
    the station side sees once each and acknowledges; nothing debug goes to stdout."""
    from firmware_sim.panel_control import send
    from station.hardware.turntable import ModbusTurntable

    proc = subprocess.Popen([sys.executable, "-m", "station.cli", "sim", "--socket", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        lines = [proc.stdout.readline().strip() for _ in range(3)]
        urls = dict(line.split(": ", 1) for line in lines)
        assert urls["panel control"].startswith("tcp://127.0.0.1:"), lines
        tt = ModbusTurntable(urls["turntable"], 1, clock=RealClock())
        tt.status()  # a Modbus exchange: the simulator must not print frames
        tt.close()
        panel = SerialFrontPanel(urls["panel"], RealClock())
        panel.open()
        try:
            seqs = [send(urls["panel control"], f"press {k}")["seq"] for k in ("start", "1", "ok")]
            got, deadline = [], time.monotonic() + 5.0
            while len(got) < 3 and time.monotonic() < deadline:
                got += [k.key for k in panel.poll_keys()]
                time.sleep(0.02)
            assert got == ["start", "1", "ok"]
            deadline = time.monotonic() + 5.0
            while send(urls["panel control"], "keys")["pending"] and time.monotonic() < deadline:
                time.sleep(0.02)
            keys = send(urls["panel control"], "keys")
            assert keys["pending"] == [] and set(seqs) <= set(keys["acked"])
            panel.show(["hello from", "the station"])
            deadline = time.monotonic() + 5.0
            while send(urls["panel control"], "lcd")["lines"][1].strip() != "the station" \
                    and time.monotonic() < deadline:
                time.sleep(0.02)
            assert send(urls["panel control"], "lcd")["lines"][:2] == ["hello from".ljust(20), "the station".ljust(20)]
            assert send(urls["panel control"], "press nokey")["ok"] is False
        finally:
            panel.close()
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=10)
        assert proc.returncode == 0
    assert ">>>>>" not in out and "send:" not in out


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_sim_stops_on_ctrl_c_and_sigterm_even_when_started_with_sigint_ignored(sig):
    """A shell without job control starts background commands with SIGINT ignored (so do
    some CI runners); `station sim` still stops cleanly on Ctrl-C, and on SIGTERM."""
    proc = subprocess.Popen([sys.executable, "-m", "station.cli", "sim", "--socket", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        lines = []
        while not lines or lines[-1] != "serving; Ctrl-C to stop":
            line = proc.stdout.readline()
            assert line, f"station sim ended before serving: {lines}"
            lines.append(line.strip())
        proc.send_signal(sig)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
