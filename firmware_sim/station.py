"""A whole simulated station on one clock: turntable slave, front panel, seedling, cameras.

Why one object: the parts of a real box share physics. The simulated turntable's
`MotionPlan` turns the platter the cameras see and drives the seedling's sway; its
light coils light the scene; the panel is the operator's. `start()` brings them up on
pty links (or socket:// for the turntable) and returns a StationConfig whose URLs point
at them, so the daemon is built exactly as for real hardware (station.hardware.factory);
only the `sim` cameras take the world from here. The world's truth (the seedling's
ground truth, the true camera parameters) is available for tests and is written next to
every simulated scan (ground_truth.json).
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

from firmware_sim.panel import SimulatedPanel
from firmware_sim.turntable import SimTurntable
from firmware_sim.world.population import draw_spec
from firmware_sim.world.scene import BlockSpec, StationWorld
from firmware_sim.world.seedling import build_seedling
from firmware_sim.world.spec import load_spec
from station.clock import Clock
from station.config import StationConfig

log = logging.getLogger("firmware_sim.station")


class _WiredWorld(StationWorld):
    """The scene lit by the simulated controller's light coils (read at every render)."""

    def __init__(self, *args, coils=None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._coils = coils

    def render_result(self, camera, t=None):
        if self._coils is not None:
            lights = self._coils()
            self.light_on = {lt.channel: bool(lights[lt.channel]) if lt.channel < len(lights) else False
                             for lt in self.lights}
        return super().render_result(camera, t)


class SimulatedStation:
    """Start with `start()`; `devices()` builds the daemon's Devices; `close()` stops all."""

    def __init__(self, station: StationConfig, clock: Clock, seedling_spec: str | Path | None = None,
                 seed: int = 0, species: str = "massoniana", transport: str = "pty",
                 camera_size: tuple[int, int] | None = None, with_panel: bool = True,
                 data_dir: Path | None = None) -> None:
        self.base = station
        self.clock = clock
        self.seed = seed
        self.transport = transport
        self.camera_size = camera_size
        self.with_panel = with_panel and station.panel is not None
        self.data_dir = data_dir
        self.spec = load_spec(seedling_spec) if seedling_spec is not None else draw_spec(seed, species)
        self.seedling = build_seedling(self.spec)
        self.turntable: SimTurntable | None = None
        self.panel: SimulatedPanel | None = None
        self.world: StationWorld | None = None
        self.station: StationConfig | None = None

    def start(self) -> StationConfig:
        st = self.base
        self.turntable = SimTurntable(self.clock, unit_id=st.turntable.unit_id,
                                      speed_dps=st.turntable.max_speed_dps, accel_dps2=st.turntable.max_accel_dps2)
        try:
            tt_url = self.turntable.serve(self.transport)
            blk = st.calibration_block
            self.world = _WiredWorld(self.seedling, self.turntable.motion, self.clock,
                                     block=BlockSpec(tuple(blk.size_mm), tuple(blk.position_mm), blk.rotation_deg),
                                     coils=lambda: self.turntable.lights)
            changes = {"turntable": dataclasses.replace(st.turntable, url=tt_url)}
            if self.with_panel:
                self.panel = SimulatedPanel(self.clock, cols=st.panel.width, rows=st.panel.lines).start()
                changes["panel"] = dataclasses.replace(st.panel, url=self.panel.url)
            else:
                changes["panel"] = None
            if self.camera_size is not None:
                w, h = self.camera_size
                changes["cameras"] = tuple(dataclasses.replace(c, width=w, height=h) for c in st.cameras)
            if self.data_dir is not None:
                changes["data_dir"] = Path(self.data_dir)
            self.station = dataclasses.replace(st, **changes)
        except BaseException:
            self.close()
            raise
        log.info("simulated station: turntable %s, panel %s, seedling seed %s",
                 tt_url, self.panel.url if self.panel else "-", getattr(self.spec, "seed", None))
        return self.station

    def devices(self, clock: Clock | None = None, frame_interval_s: float = 0.05):
        """The daemon's Devices over this simulator (real drivers on its links)."""
        from station.hardware.factory import build_devices

        if self.station is None:
            raise RuntimeError("SimulatedStation.devices(): call start() first")
        return build_devices(self.station, clock or self.clock, world=self.world, seed=self.seed,
                             frame_interval_s=frame_interval_s)

    def write_ground_truth(self, scan_path: Path) -> dict:
        from firmware_sim.world.ground_truth import write_ground_truth

        return write_ground_truth(Path(scan_path) / "ground_truth.json", self.seedling)

    def close(self) -> None:
        if self.panel is not None:
            self.panel.close()
            self.panel = None
        if self.turntable is not None:
            self.turntable.close()
            self.turntable = None

    def __enter__(self) -> "SimulatedStation":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()
