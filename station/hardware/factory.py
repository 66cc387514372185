"""Build the station's devices from its station file: real drivers or the simulator's.

The daemon does not know whether it talks to a simulator except by the URLs in its
config: the turntable is always `ModbusTurntable` (over a serial port or the
simulator's pty / socket), the panel always `SerialFrontPanel`. Only cameras differ by
driver: `genicam` opens a GenTL device; `sim` needs the synthetic world, which only a
running `SimulatedStation` (firmware_sim/station.py) can hand in.
"""

from __future__ import annotations

from station.clock import Clock
from station.config import CameraConfig, StationConfig
from station.hardware.protocols import Camera


class DeviceConfigError(ValueError):
    """A station file asks for a device this process cannot build (says which and why)."""


def build_turntable(st: StationConfig, clock: Clock):
    from station.hardware.turntable import ModbusTurntable

    t = st.turntable
    return ModbusTurntable(t.url, t.unit_id, baudrate=t.baudrate, timeout_s=t.timeout_s, retries=t.retries,
                           poll_interval_s=t.poll_interval_s, arrival_tolerance_deg=t.arrival_tolerance_deg,
                           move_timeout_s=t.move_timeout_s, max_correction_attempts=t.max_correction_attempts,
                           clock=clock)


def build_panel(st: StationConfig, clock: Clock):
    if st.panel is None:
        return None
    from station.hardware.panel import SerialFrontPanel

    panel = SerialFrontPanel(st.panel.url, clock, width=st.panel.width, lines=st.panel.lines)
    panel.open()
    return panel


def camera_selector(cc: CameraConfig) -> int | str:
    """The GenICam device selector of a camera entry: `device` (digits = an index), or 0."""
    if cc.device is None:
        return 0
    return int(cc.device) if cc.device.isdigit() else cc.device


def build_camera(cc: CameraConfig, clock: Clock, world=None, seed: int = 0,
                 frame_interval_s: float = 0.05) -> Camera:
    if cc.driver == "genicam":
        from station.hardware.genicam_camera import GenICamCamera

        return GenICamCamera(cc.name, str(cc.cti), camera_selector(cc), clock)
    if world is None:
        raise DeviceConfigError(f"camera {cc.name!r}: driver 'sim' needs the simulator "
                                f"(run with --sim, or use a station file with genicam cameras)")
    from firmware_sim.camera import SimCamera

    # the simulator's cameras are the true ones (lens distortion the station must calibrate)
    return SimCamera(cc.name, world, cc.sim_true_intrinsics(), cc.nominal_pose(), clock,
                     exposure_us=cc.exposure_us or 20_000.0, frame_interval_s=frame_interval_s,
                     seed=seed)


def build_devices(st: StationConfig, clock: Clock, world=None, seed: int = 0,
                  frame_interval_s: float = 0.05):
    """Turntable (+ lights), panel (opened, or None), cameras (not yet opened) -> Devices."""
    from station.daemon import Devices

    turntable = build_turntable(st, clock)
    panel = None
    try:
        cameras = {cc.name: build_camera(cc, clock, world, seed + i, frame_interval_s)
                   for i, cc in enumerate(st.cameras)}
        panel = build_panel(st, clock)
    except BaseException:
        turntable.close()
        raise
    return Devices(turntable=turntable, cameras=cameras, panel=panel)
