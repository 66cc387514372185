"""Build the station's devices from its station file: real drivers, and the simulator's
cameras where it hands them in.

The daemon does not know whether it talks to a simulator except by the URLs in its
config: the turntable is always `ModbusTurntable` (over a serial port or the
simulator's pty / socket), the panel always `SerialFrontPanel`. Only cameras differ by
driver: `genicam` opens a GenTL device; `sim` cameras are built by a running
`SimulatedStation` (firmware_sim/station.py) and handed in as `sim_cameras`, so this
module never imports the simulator.
"""

from __future__ import annotations

from collections.abc import Mapping

from station.clock import Clock
from station.config import CameraConfig, StationConfig
from station.hardware.devices import Devices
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


def build_camera(cc: CameraConfig, clock: Clock, sim_cameras: Mapping[str, Camera] | None = None) -> Camera:
    """The camera of a station-file entry: a GenICam device, or the simulator's (`sim`)."""
    if cc.driver == "genicam":
        from station.hardware.genicam_camera import GenICamCamera

        return GenICamCamera(cc.name, str(cc.cti), camera_selector(cc), clock)
    if sim_cameras is None or cc.name not in sim_cameras:
        raise DeviceConfigError(f"camera {cc.name!r}: driver 'sim' needs the simulator "
                                f"(run with --sim, or use a station file with genicam cameras)")
    return sim_cameras[cc.name]


def build_devices(st: StationConfig, clock: Clock, sim_cameras: Mapping[str, Camera] | None = None) -> Devices:
    """Turntable (+ lights), panel (opened, or None), cameras (not yet opened) -> Devices."""
    turntable = build_turntable(st, clock)
    panel = None
    try:
        cameras = {cc.name: build_camera(cc, clock, sim_cameras) for cc in st.cameras}
        panel = build_panel(st, clock)
    except BaseException:
        turntable.close()
        raise
    return Devices(turntable=turntable, cameras=cameras, panel=panel)
