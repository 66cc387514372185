"""station/scan_run.py with fake devices: the run's logic without simulators or wires.

The fakes implement the protocols (station/hardware/protocols.py, devices.py) in a few
lines each: a table that arrives after a few polls, cameras that return a still image,
a host that records what the run asked of the station. The real logic under test is
ScanRun's (moves, the operator's keys between polls, endings); the Capturer and the
scan folder are the real ones.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from station.capture import Capturer
from station.clock import VirtualClock
from station.hardware.devices import Devices, TurntableController
from station.hardware.protocols import (Camera, CameraSettings, ConfigureReport, Frame, TurntableFault,
                                        TurntableStatus)
from station.machine import StationMachine
from station.panel_ui import Command, PanelUI
from station.scan.folder import ScanFolder
from station.scan_run import ScanHost, ScanRun


class FakeTurntable:
    """Moves take `polls` status polls; `fault_at_move` makes that move stall."""

    def __init__(self, clock: VirtualClock, polls: int = 3) -> None:
        self.clock, self.polls = clock, polls
        self.position = 0.0
        self.target = 0.0
        self.left = 0
        self.calls: list[tuple] = []
        self.fault_at_move: int | None = None
        self.moves = 0
        self.faulted = False
        self.lights: dict[int, bool] = {}

    def home(self) -> None:
        self.calls.append(("home",))
        self.position = self.target = 0.0

    def start_move_by(self, delta_deg: float) -> float:
        self.calls.append(("move", delta_deg))
        self.moves += 1
        self.target = self.target + delta_deg
        self.left = self.polls
        return self.target

    def status(self) -> TurntableStatus:
        self.calls.append(("status",))
        if self.fault_at_move == self.moves and self.left:
            self.faulted, self.left = True, 0
        elif self.left:
            self.left -= 1
            if not self.left:
                self.position = self.target
        return TurntableStatus(self.position, self.target, bool(self.left), True, self.faulted, self.faulted,
                               2 if self.faulted else 0)

    def wait_arrived(self, target_deg: float, on_poll=None) -> float:
        while True:
            st = self.status()
            if st.fault:
                raise TurntableFault(f"fake turntable: stalled at {st.position_deg:.2f} deg")
            if not st.moving:
                return st.position_deg
            if on_poll is not None:
                on_poll()
            self.clock.sleep(0.02)

    def move_by(self, delta_deg: float) -> float:
        return self.wait_arrived(self.start_move_by(delta_deg))

    def stop(self) -> None:
        self.calls.append(("stop",))
        self.left = min(self.left, 1)

    def estop(self) -> None:
        self.calls.append(("estop",))
        self.left, self.faulted = 0, True

    def clear_fault(self) -> None:
        self.faulted = False

    def set_motion(self, speed_dps: float, accel_dps2: float) -> None:
        self.calls.append(("set_motion", speed_dps, accel_dps2))

    def set_shaper(self, impulses=None) -> None:
        self.calls.append(("set_shaper", impulses))

    def set_lights(self, channels: dict[int, bool]) -> None:
        self.lights.update(channels)

    def close(self) -> None:
        pass


class StillCamera:
    """A camera watching a plant that never sways: every frame the same."""

    def __init__(self, name: str, clock: VirtualClock, width: int, height: int) -> None:
        self.name, self.clock = name, clock
        self.size = (width, height)
        self.image = np.random.default_rng(len(name)).integers(0, 255, (height, width, 3), dtype=np.uint8)

    def open(self) -> None:
        pass

    def configure(self, settings: CameraSettings) -> ConfigureReport:
        w, h = settings.width or self.size[0], settings.height or self.size[1]
        rep = ConfigureReport()
        if (w, h) != (self.image.shape[1], self.image.shape[0]):
            rng = np.random.default_rng(len(self.name))
            self.image = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
        rep.applied.update(width=w, height=h)
        return rep

    def grab(self, timeout_s: float) -> Frame:
        self.clock.sleep(0.05)
        return Frame(self.image.copy(), self.clock.now(), self.name, {"index": 0})

    def close(self) -> None:
        pass


class FakeHost:
    def __init__(self, lights_log: list) -> None:
        self.queued: list[Command] = []
        self.script: dict[int, list[Command]] = {}  # after N calls to commands(): these
        self.calls = 0
        self.faults: list[tuple[str, bool]] = []
        self.registered: list[str] = []
        self.enqueued: list[str] = []
        self.lights_log = lights_log
        self.stop_after_view: int | None = None
        self.views_done = 0

    def commands(self) -> list[Command]:
        self.calls += 1
        out, self.queued = self.queued + self.script.pop(self.calls, []), []
        return out

    def put_back(self, command: Command) -> None:
        self.queued.append(command)

    def fault(self, message: str, estop: bool = False) -> None:
        self.faults.append((message, estop))

    def lights(self, on: bool) -> None:
        self.lights_log.append(on)

    def register(self, folder: ScanFolder) -> None:
        self.registered.append(folder.status()["status"])

    def enqueue(self, folder: ScanFolder) -> int | None:
        self.enqueued.append(folder.path.name)
        return 7

    def tick(self) -> None:
        pass

    def terminating(self) -> bool:
        return self.stop_after_view is not None and self.views_done >= self.stop_after_view

    def progress(self, done: int, views: int, phase: str) -> None:
        if phase == "captured":
            self.views_done = done


@pytest.fixture
def run_factory(tmp_path, small_station_profile):
    station, profile = small_station_profile(64, 46, fixed_delay_s=0.1)

    def make(views: int = 4):
        clock = VirtualClock()
        tt = FakeTurntable(clock)
        cams = {c.name: StillCamera(c.name, clock, 64, 46) for c in station.cameras}
        devices = Devices(turntable=tt, cameras=cams)
        capturer = Capturer(cams, station, profile, clock, settle_width=64)
        capturer.prepare()
        machine = StationMachine(make_safe=lambda state: None, clock=clock)
        machine.fire("booted", "test")
        machine.fire("homed", "test")
        ui = PanelUI(None, 20, 4)
        folder = ScanFolder.create(tmp_path / f"data{time.perf_counter_ns()}", "P-9", profile, station,
                                   {"cameras": {}, "warnings": []}, started_at=time.time(), views=views,
                                   cameras=list(cams))
        lights: list[bool] = []
        host = FakeHost(lights)
        run = ScanRun(folder, 0, devices=devices, capturer=capturer, machine=machine, ui=ui, clock=clock,
                      profile=profile, host=host)
        return run, tt, host, folder, machine
    return make


def test_the_fakes_satisfy_the_protocols(run_factory):
    run, tt, host, _, _ = run_factory()
    assert isinstance(tt, TurntableController)
    assert all(isinstance(c, Camera) for c in run.devices.cameras.values())
    assert isinstance(host, ScanHost)


def test_a_complete_run_steps_every_view_and_hands_the_scan_over(run_factory):
    run, tt, host, folder, machine = run_factory(views=4)
    out = run.run("new scan")
    assert out.status == "complete" and out.job_id == 7 and out.views_done == 4
    assert [c[1] for c in tt.calls if c[0] == "move"] == [5.0, 5.0, 5.0]  # view 0 is where it stands
    assert tt.calls[0][0] == "set_motion" and tt.calls[0][1:] == (run.profile.scan.speed_dps,
                                                                   run.profile.scan.accel_dps2)
    assert host.lights_log == [True, False] and host.enqueued == [folder.path.name]
    assert folder.status()["status"] == "complete" and len(folder.manifest()) == 8
    assert [r["encoder_deg"] for r in folder.manifest() if r["camera"] == "front"] == [0.0, 5.0, 10.0, 15.0]
    assert machine.state == "idle" and run.ui.render()[0] == "Scan complete"


def test_a_stop_key_between_polls_stops_the_motor_and_ends_incomplete(run_factory):
    run, tt, host, folder, machine = run_factory(views=4)
    host.script[6] = [Command("stop")]  # read during a move's polls
    out = run.run("new scan")
    assert out.status == "incomplete" and folder.status()["status"] == "incomplete"
    i = tt.calls.index(("stop",))
    assert tt.calls[i - 1] == ("status",) and tt.calls[i - 2][0] != "stop"  # right after a poll, not later
    assert run.stop_key_at is not None and host.lights_log[-1] is False
    assert machine.state == "idle" and run.ui.render()[0] == "Scan stopped"


def test_an_estop_key_goes_on_the_wire_before_the_next_poll(run_factory):
    run, tt, host, folder, _ = run_factory(views=4)
    host.script[6] = [Command("estop")]
    out = run.run("new scan")
    i = tt.calls.index(("estop",))
    assert ("status",) not in tt.calls[i:i + 1] and tt.calls[i - 1] == ("status",)
    assert out.status == "interrupted" and host.faults == [("e-stop pressed", True)]
    assert folder.status()["status"] == "scanning"  # resumable


def test_a_turntable_fault_is_handed_to_the_host_and_the_scan_stays_resumable(run_factory):
    run, tt, host, folder, _ = run_factory(views=4)
    tt.fault_at_move = 2
    out = run.run("new scan")
    assert out.status == "interrupted" and out.views_done == 2
    assert len(host.faults) == 1 and "stalled" in host.faults[0][0] and not host.faults[0][1]
    assert folder.status()["status"] == "scanning" and {r["view"] for r in folder.manifest()} == {0, 1}


def test_a_shutdown_request_checkpoints_after_the_current_view(run_factory):
    run, tt, host, folder, _ = run_factory(views=4)
    host.stop_after_view = 2
    out = run.run("new scan")
    assert out.status == "interrupted" and out.views_done == 2
    cp = [e for e in folder.events() if e["event"] == "checkpoint"]
    assert cp and cp[0]["next_view"] == 2 and host.lights_log[-1] is False


def test_other_keys_during_a_run_are_refused_on_the_panel(run_factory):
    run, tt, host, folder, _ = run_factory(views=3)
    host.script[3] = [Command("start", "P-2")]
    out = run.run("new scan")
    assert out.status == "complete"  # refused, not obeyed
