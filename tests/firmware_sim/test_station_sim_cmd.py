"""`station sim --socket`: every simulated device on consecutive TCP ports, reachable
with the station's real drivers through socket:// URLs (as profiles/station-sim.yaml
expects)."""

import signal
import subprocess
import sys
import time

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
