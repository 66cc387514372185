"""A technician at a shell: `station ack` / `station estop` reach the daemon through its
owner-only Unix socket and act exactly like the panel's keys."""

from __future__ import annotations

import subprocess
import sys

from e2e_rig import wait_for
from firmware_sim.faults import Fault
from station.control import StatusServer, request


def _serve(rig, tmp_path):
    return StatusServer(tmp_path / "station.sock", rig.daemon.status,
                        actions=rig.daemon.control_actions()).start()


def _cli(sock, action):
    return subprocess.run([sys.executable, "-m", "station.cli", action, "--socket", str(sock)],
                          capture_output=True, text=True, timeout=60)


def test_station_ack_leaves_a_fault_like_the_panel_ok(rig_factory, tmp_path):
    rig = rig_factory(views=6)
    server = _serve(rig, tmp_path)
    try:
        rig.panel.type_digits("7")
        rig.panel.press("start")
        rig.wait_lcd("view 2/6")
        rig.sim.turntable.faults.arm(Fault.STALL, times=1, value=2.0)
        rig.wait_lcd("FAULT")
        r = _cli(server.socket_path, "ack")
        assert r.returncode == 0, r.stderr
        # acknowledged -> re-homed -> the unfinished scan is offered, as after the panel's OK
        rig.wait_lcd("Unfinished scan")
        assert rig.daemon.machine.state != "fault"
        reply = request(server.socket_path, "selfdestruct")
        assert not reply["ok"] and "'ack'" in reply["error"]
    finally:
        server.stop()


def test_station_estop_from_a_shell_stops_the_table(rig_factory, tmp_path):
    rig = rig_factory(views=6)
    server = _serve(rig, tmp_path)
    try:
        rig.panel.type_digits("8")
        rig.panel.press("start")
        rig.wait_lcd("view 2/6")
        assert _cli(server.socket_path, "estop").returncode == 0
        rig.wait_lcd("E-STOP")
        tt = rig.sim.turntable
        wait_for(lambda: not tt.motion.is_moving(rig.clock.now()), 10, "table at rest")
        assert not any(tt.lights)
        assert "ESTOP" in [e.command for e in tt.wire_log]
    finally:
        server.stop()


def test_no_daemon_is_a_clear_error(tmp_path):
    r = _cli(tmp_path / "nobody.sock", "ack")
    assert r.returncode == 3 and "station ack" in r.stderr
