"""station/panel_ui.py: keys -> commands and state -> screens, with a recording panel."""

from __future__ import annotations

import pytest

from station.hardware.protocols import FrontPanel, KeyEvent
from station.panel_ui import MAX_ID_LEN, Command, PanelUI


class RecordingPanel:
    """A FrontPanel that keeps what was shown (a real driver sends only changed lines)."""

    def __init__(self) -> None:
        self.shows: list[list[str]] = []
        self.leds: list[str] = []

    def poll_keys(self) -> list[KeyEvent]:
        return []

    def show(self, lines: list[str]) -> None:
        self.shows.append(list(lines))

    def set_led(self, state: str) -> None:
        self.leds.append(state)

    def beep(self, ms: int = 100) -> None:
        pass

    def close(self) -> None:
        pass


def keys(*names: str) -> list[KeyEvent]:
    return [KeyEvent(k) for k in names]


@pytest.fixture
def ui():
    p = RecordingPanel()
    assert isinstance(p, FrontPanel)
    u = PanelUI(p, 20, 4)
    u.show_idle()
    return u, p


def test_digits_make_a_plant_id_and_start_asks_for_a_scan(ui):
    u, p = ui
    assert u.handle(keys("0", "0", "4", "2", "back", "2")) == []
    assert p.shows[-1][1] == "Plant ID: P0042_" and p.leds[-1] == "green"
    assert u.handle(keys("start")) == [Command("start", "P0042")]


def test_start_without_an_id_is_a_hint_not_a_command(ui):
    u, p = ui
    assert u.handle(keys("start")) == []
    assert "enter plant ID first" in p.shows[-1]


def test_the_id_is_capped(ui):
    u, _ = ui
    u.handle(keys(*["1"] * (MAX_ID_LEN + 5)))
    assert u.plant_id == "1" * MAX_ID_LEN


@pytest.mark.parametrize("screen", ["idle", "scanning", "fault", "estop", "resume", "result"])
def test_stop_and_estop_are_recognised_on_every_screen(ui, screen):
    u, _ = ui
    {"idle": lambda: u.show_idle(), "scanning": lambda: u.show_scanning("P1", 2, 6, "rotating"),
     "fault": lambda: u.show_fault("turntable: stalled"), "estop": lambda: u.show_fault("e-stop", estop=True),
     "resume": lambda: u.show_resume("scan", "P1", 3, 6), "result": lambda: u.show_result("Scan complete", "P1")}[screen]()
    assert u.handle(keys("estop")) == [Command("estop")]
    assert u.handle(keys("stop")) == [Command("stop")]


def test_fault_screen_only_ok_acknowledges_and_the_message_wraps(ui):
    u, p = ui
    u.show_fault("turntable: stalled during the move to 10.00 deg (at 7.00 deg)")
    assert p.shows[-1][0] == "FAULT" and p.shows[-1][-1] == "OK=acknowledge" and p.leds[-1] == "red"
    assert all(len(line) <= 20 for line in p.shows[-1]) and "turntable: stalled" in p.shows[-1][1]
    assert u.handle(keys("back", "1")) == []
    assert u.handle(keys("ok")) == [Command("ack")]


def test_resume_offer_ok_resumes_back_closes(ui):
    u, p = ui
    u.show_resume("20261216_P1_1", "P1", 4, 6)
    assert p.shows[-1][:2] == ["Unfinished scan", "P1 view 4/6"]
    assert u.handle(keys("ok")) == [Command("resume", "20261216_P1_1")]
    assert u.handle(keys("back")) == [Command("close", "20261216_P1_1")]


def test_a_result_screen_gives_way_to_a_new_id(ui):
    u, p = ui
    u.show_result("Scan complete", "P1 6/6 views", "queued job 3")
    assert u.handle(keys("7")) == [] and u.plant_id == "7" and p.shows[-1][0] == "Ready"


def test_a_flash_note_sits_under_the_screen_and_unchanged_screens_are_not_resent(ui):
    u, p = ui
    u.show_scanning("P1", 2, 6, "settling")
    n = len(p.shows)
    u.show_scanning("P1", 2, 6, "settling")
    assert len(p.shows) == n  # nothing new to send
    u.flash("cannot start a scan while scanning")
    assert p.shows[-1][0] == "Scan P1" and "cannot start a scan" in " ".join(p.shows[-1][2:])


def test_without_a_panel_the_screens_still_render(ui):
    u = PanelUI(None, 16, 2)
    u.show_scanning("P12", 3, 72, "rotating")
    assert u.render() == ["Scan P12", "view 3/72"]
