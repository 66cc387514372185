"""A whole simulated station on one clock: turntable slave, front panel, seedling, cameras.

Why one object: the parts of a real box share physics. The simulated turntable's
`MotionPlan` turns the platter the cameras see and drives the seedling's sway; its
light coils light the scene; the panel is the operator's. `start()` brings them up on
pty links (or socket:// for the turntable) and returns a StationConfig whose URLs point
at them, so the daemon is built exactly as for real hardware (station.hardware.factory);
only the `sim` cameras take the world from here. The world's truth (the seedling's
ground truth, the true camera parameters) is available for tests and is written into
every simulated scan at its creation (ground_truth.json).

One world: the true cameras (`true_cameras`) are the station file's nominal poses moved
by a small perturbation seeded by the station file's `sim.seed`, with the true lens of
its `sim:` section; `station calibrate --sim` (firmware_sim/calibration_rig.py) and the scans
here use the same ones, so a simulated scan's calibration is its cameras'. Frames
smaller than the station file's sensor are that sensor binned, as on the calibration rig.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import zlib
from pathlib import Path

import numpy as np

from firmware_sim.panel import SimulatedPanel
from firmware_sim.turntable import SimTurntable
from firmware_sim.world.population import draw_spec
from firmware_sim.world.scene import BlockSpec, StationWorld
from firmware_sim.world.seedling import build_seedling
from firmware_sim.world.spec import load_spec
from station.camera_model import Intrinsics, Pose, rotation
from station.clock import Clock
from station.config import CameraConfig, StationConfig

log = logging.getLogger("firmware_sim.station")


TRUE_POSE_SHIFT_MM = 3.0  # how far the true cameras stand from the station file's nominal ones
TRUE_POSE_TURN_DEG = 0.4


def perturbed_pose(nominal: Pose, rng: np.random.Generator, shift_mm: float, turn_deg: float) -> Pose:
    """The nominal camera moved by up to `shift_mm` and turned by up to `turn_deg`."""
    dR = rotation("x", rng.uniform(-turn_deg, turn_deg)) @ rotation("y", rng.uniform(-turn_deg, turn_deg)) \
        @ rotation("z", rng.uniform(-turn_deg, turn_deg))
    c = nominal.center + rng.uniform(-shift_mm, shift_mm, 3)
    R = dR @ nominal.R
    return Pose(R, -R @ c)


@dataclasses.dataclass(frozen=True)
class TrueCamera:
    """One simulated camera as it really is: lens at the station file's sensor size and pose
    world -> camera (the world frame of station/camera_model.py: the plant frame at encoder 0)."""

    name: str
    intrinsics: Intrinsics
    pose: Pose

    def at_size(self, width: int, height: int) -> Intrinsics:
        """The sensor binned to `width` x `height`."""
        i = self.intrinsics
        return i if (i.width, i.height) == (width, height) else i.scaled(width, height)


def true_intrinsics(station: StationConfig, name: str) -> Intrinsics:
    """Camera `name`'s true lens at its width x height: the station file's nominal lens with
    the `sim:` section's distortion and principal offset (what calibration must recover)."""
    cc, sim = station.camera(name), station.sim.camera(name)
    return Intrinsics.from_lens(cc.width, cc.height, cc.focal_mm, cc.pixel_um, sim.distortion,
                                sim.principal_offset_px)


def true_cameras(station: StationConfig, seed: int | None = None) -> dict[str, TrueCamera]:
    """The simulated station's true cameras (seed: the station file's `sim.seed`). Each camera
    draws from its own stream, so adding a camera does not move the others."""
    seed = int(station.sim.seed if seed is None else seed)
    out = {}
    for cc in station.cameras:
        rng = np.random.default_rng([seed, zlib.crc32(cc.name.encode("utf-8"))])
        out[cc.name] = TrueCamera(cc.name, true_intrinsics(station, cc.name),
                                  perturbed_pose(cc.nominal_pose(), rng, TRUE_POSE_SHIFT_MM, TRUE_POSE_TURN_DEG))
    return out


def binned_camera(cc: CameraConfig, width: int, height: int) -> CameraConfig:
    """The camera entry for its sensor binned to `width` x `height`: bigger pixels, same lens,
    so the nominal lens of the copy next to a scan still describes the images."""
    return dataclasses.replace(cc, width=width, height=height, pixel_um=cc.pixel_um * cc.width / width)


def binned_station(station: StationConfig, width: int, height: int) -> StationConfig:
    """The station with every camera binned to `width` x `height` (binned_camera), its `sim:`
    lenses' principal offsets scaled with them."""
    cams = {c.name: c for c in station.cameras}
    sim = {n: dataclasses.replace(s, principal_offset_px=(s.principal_offset_px[0] * width / cams[n].width,
                                                          s.principal_offset_px[1] * height / cams[n].height))
           for n, s in station.sim.cameras.items()}
    return dataclasses.replace(station, cameras=tuple(binned_camera(c, width, height) for c in station.cameras),
                               sim=dataclasses.replace(station.sim, cameras=sim))


class _WiredWorld(StationWorld):
    """The scene lit by the simulated controller's light coils (read at every render)."""

    def __init__(self, *args, coils=None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._coils = coils

    def scene_at(self, t=None):
        if self._coils is not None:
            lights = self._coils()
            self.light_on = {lt.channel: bool(lights[lt.channel]) if lt.channel < len(lights) else False
                             for lt in self.lights}
        return super().scene_at(t)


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
        self._cameras: list = []  # the SimCameras devices() made (closed with the station)
        self.spec = load_spec(seedling_spec) if seedling_spec is not None else draw_spec(seed, species)
        self.seedling = build_seedling(self.spec)
        self.true_cameras = true_cameras(station)
        self._gt: dict | None = None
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
                binned = binned_station(st, w, h)
                changes["cameras"], changes["sim"] = binned.cameras, binned.sim
            if self.data_dir is not None:
                changes["data_dir"] = Path(self.data_dir)
            self.station = dataclasses.replace(st, **changes)
        except BaseException:
            self.close()
            raise
        log.info("simulated station: turntable %s, panel %s, seedling seed %s",
                 tt_url, self.panel.url if self.panel else "-", getattr(self.spec, "seed", None))
        return self.station

    def devices(self, clock: Clock | None = None, frame_interval_s: float = 0.05,
                parallel_exposures: bool = False):
        """The daemon's Devices over this simulator: real drivers on its links, and its
        cameras (`SimCamera`s at the true poses and lenses) for the `sim` entries.
        `parallel_exposures`: each camera renders its triggered exposures in a process of
        its own, so a capture's cameras render side by side (the same frames; each process
        costs a few seconds to start, which a long scan repays)."""
        from firmware_sim.camera import SimCamera
        from station.hardware.factory import build_devices

        if self.station is None:
            raise RuntimeError("SimulatedStation.devices(): call start() first")
        clock = clock or self.clock
        cameras = {}
        for i, cc in enumerate(self.station.cameras):
            if cc.driver != "sim":
                continue
            true = self.true_cameras[cc.name]
            cam = SimCamera(cc.name, self.world, true.at_size(cc.width, cc.height), true.pose, clock,
                            exposure_us=cc.exposure_us or 20_000.0, frame_interval_s=frame_interval_s,
                            seed=self.seed + i, parallel_exposures=parallel_exposures)
            cam.native = true.intrinsics
            cameras[cc.name] = cam
            self._cameras.append(cam)
        devices = build_devices(self.station, clock, sim_cameras=cameras)
        devices.scan_files.append(self.scan_files)
        return devices

    def ground_truth(self) -> dict:
        """ground_truth.json: the seedling's traits, the true cameras at the scans' image size,
        the block as placed (docs/scan-format.md)."""
        from firmware_sim.world.ground_truth import ground_truth, station_truth

        if self.station is None:
            raise RuntimeError("SimulatedStation.ground_truth(): call start() first")
        if self._gt is None:
            sizes = {c.name: (c.width, c.height) for c in self.station.cameras}
            self._gt = {**ground_truth(self.seedling),
                        **station_truth(self.true_cameras, sizes, self.world.block, self.base.sim.seed)}
        return self._gt

    def scan_files(self) -> dict[str, bytes]:
        """What the daemon puts into every new scan folder (Devices.scan_files)."""
        from firmware_sim.world.ground_truth import truth_mesh_npz

        # the seedling (pot, soil, stem, needles or leaves) and the block: what the cloud holds
        surfaces = list(self.seedling.parts)
        if self.world.block is not None:
            surfaces.append(self.world.block.mesh_part())
        return {"ground_truth.json": (json.dumps(self.ground_truth(), indent=2, sort_keys=True) + "\n").encode(),
                "ground_truth_mesh.npz": truth_mesh_npz(surfaces)}

    def write_ground_truth(self, scan_path: Path) -> dict:
        from station.atomic import write_json_atomic

        gt = self.ground_truth()
        write_json_atomic(Path(scan_path) / "ground_truth.json", gt)
        return gt

    def close(self) -> None:
        for cam in self._cameras:  # their render processes, if any, end with them
            cam.close()
        self._cameras = []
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
