"""A simulated station with the daemon running in a thread; the operator uses the panel.

Small and fast: cameras binned to 160 x 115 (the settle frames' size: the panel flows under
test do not need more pixels, and rendering is most of a view's cost), few views, a
VirtualClock (the simulators answer from their own threads; the daemon's idle loop yields a
little real time to them).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from pathlib import Path

import pytest

from firmware_sim.station import SimulatedStation
from station.clock import VirtualClock
from station.config import load_profile, load_station
from station.daemon import Daemon

REPO = Path(__file__).resolve().parents[2]
STATION = REPO / "profiles" / "station-sim.yaml"
PROFILE = REPO / "profiles" / "massoniana-1y.yaml"
SIZE = (160, 115)


def patient(station):
    """The station with a 1 s Modbus reply timeout: on a loaded 2-core CI machine the
    simulator's thread can miss 0.3 s four times running; these tests are not about
    reply timing (tests/hardware and tests/firmware_sim are)."""
    return dataclasses.replace(station, turntable=dataclasses.replace(station.turntable, timeout_s=1.0))


def wait_for(cond, timeout_s: float = 60.0, what: str = "condition"):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        v = cond()
        if v:
            return v
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


class Rig:
    def __init__(self, data_dir: Path, views: int = 6, seed: int = 3, profile=None, resume_policy="ask",
                 size: tuple[int, int] = SIZE):
        self.clock = VirtualClock(real_pause_s=0.002)  # the idle loop polls: let the simulators run
        self.sim = SimulatedStation(patient(load_station(STATION)), self.clock, seed=seed, camera_size=size,
                                    data_dir=data_dir)
        self.station = self.sim.start()
        self.devices = self.sim.devices()
        self.profile = profile or load_profile(PROFILE)
        self.daemon = Daemon(self.station, self.profile, self.devices, self.clock, data_dir=data_dir,
                             views=views, resume_policy=resume_policy, settle_width=160)
        self.data_dir = data_dir
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name="daemon", daemon=True)

    def _run(self):
        try:
            self.daemon.run()
        except BaseException as e:  # noqa: BLE001 - reported by the test
            self.error = e
            raise

    @property
    def panel(self):
        return self.sim.panel

    def lcd(self) -> str:
        return "\n".join(self.panel.lcd_lines())

    def wait_lcd(self, *texts: str, timeout_s: float = 90.0) -> str:
        """Wait until the LCD shows every one of `texts` on a whole screen: the station
        sends one frame per changed line, so a screen is read only once all the lines
        the station last sent (`SerialFrontPanel.shown`) have arrived."""
        def seen():
            if self.error is not None:
                raise AssertionError(f"daemon died: {self.error!r}")
            lines = self.panel.lcd_lines()
            screen = "\n".join(lines)
            return screen if all(t in screen for t in texts) and lines == self.devices.panel.shown else None
        return wait_for(seen, timeout_s, f"LCD to show {texts!r} (shows {self.lcd()!r})")

    def start(self) -> "Rig":
        self.thread.start()
        self.wait_lcd("Ready")
        return self

    def stop(self):
        self.daemon.terminate()
        self.thread.join(timeout=30)
        self.devices.close()
        self.sim.close()


@pytest.fixture
def rig_factory(tmp_path):
    rigs = []

    def make(**kw):
        r = Rig(kw.pop("data_dir", tmp_path / "data"), **kw)
        rigs.append(r)
        return r.start()

    yield make
    for r in rigs:
        r.stop()


def slow_profile(speed_dps: float = 4.0, accel_dps2: float = 20.0):
    p = load_profile(PROFILE)
    return dataclasses.replace(p, scan=dataclasses.replace(p.scan, speed_dps=speed_dps, accel_dps2=accel_dps2))
