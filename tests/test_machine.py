"""The daemon's state machine: allowed paths, refusals with reasons, safe states."""

import logging

import pytest

from station.machine import CommandRefused, StationMachine


def _idle(safe=None):
    m = StationMachine(make_safe=safe)
    m.fire("booted", "devices open")
    m.fire("homed", "index found")
    return m


def test_full_scan_path_logs_every_transition(caplog):
    caplog.set_level(logging.INFO, logger="station.machine")
    m = _idle()
    m.fire("start_scan", "plant 7")
    assert m.scanning and m.phase == "rotating"
    for trig in ("settle", "capture", "rotate", "settle", "capture", "hand_over", "handed_over"):
        m.fire(trig, f"because {trig}")
    assert m.state == "idle" and not m.scanning
    pairs = [(r.old, r.new) for r in m.history]
    assert pairs[:3] == [("booting", "homing"), ("homing", "idle"), ("idle", "scanning_rotating")]
    assert pairs[-1] == ("handing_over", "idle")
    assert "state scanning_capturing -> handing_over (hand_over): because hand_over" in caplog.text


@pytest.mark.parametrize("state_path, trigger, words", [
    ([], "start_scan", "while booting"),
    (["booted"], "start_scan", "wait for homing"),
    (["booted", "homed", "start_scan"], "start_scan", "a scan is running"),
    (["booted", "homed", "fail"], "start_scan", "acknowledge the fault first"),
    (["booted", "homed", "emergency_stop"], "home", "release the e-stop"),
    (["booted", "homed"], "acknowledge", "cannot acknowledge while idle"),
    (["booted", "homed"], "capture", "cannot capture while idle"),
])
def test_refused_commands_say_why(state_path, trigger, words):
    m = StationMachine()
    for t in state_path:
        m.fire(t, "setup")
    before = m.state
    with pytest.raises(CommandRefused) as ei:
        m.fire(trigger, "operator")
    assert words in str(ei.value)
    assert m.state == before  # a refusal changes nothing


@pytest.mark.parametrize("trigger, dest", [("fail", "fault"), ("emergency_stop", "estop")])
def test_fault_and_estop_make_safe_and_need_acknowledge(trigger, dest):
    calls = []
    m = _idle(safe=calls.append)
    m.fire("start_scan", "x")
    m.fire("settle", "x")
    m.fire(trigger, "stall at 12 deg")
    assert m.state == dest and calls == [dest]
    assert m.reason == "stall at 12 deg"
    for t in ("start_scan", "homed", "rotate", "booted"):
        with pytest.raises(CommandRefused):
            m.fire(t, "try to leave")
    m.fire("acknowledge", "ok pressed")
    assert m.state == "homing"  # a faulted table finds its index again first
    m.fire("homed", "index found")
    assert m.state == "idle"


def test_estop_from_fault_and_unknown_trigger():
    m = _idle()
    m.fire("fail", "comm lost")
    m.fire("emergency_stop", "pressed")
    assert m.state == "estop"
    with pytest.raises(ValueError, match="unknown trigger"):
        m.fire("fly", "no")
