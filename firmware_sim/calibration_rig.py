"""The simulated station for `station calibrate ... --sim`: world, cameras, turntable, truth.

The turntable is the firmware simulator's Modbus slave driven through the real
`ModbusTurntable` driver (so encoder angles come from the device, as on a real box);
the cameras are `SimCamera`s at the simulated station's true cameras
(`firmware_sim.station.true_cameras`: the station file's nominal poses moved by up to
3 mm / 0.4 deg, seeded by its `sim.seed`, and the true lens of its `sim:` section), the very cameras
`station scan --sim` renders with, so a simulated scan's calibration is its cameras'.
`seed` draws the rest (table start angle, block placement, sensor noise).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from firmware_sim.camera import SimCamera
from firmware_sim.render import Light, RenderSettings
from firmware_sim.station import perturbed_pose, true_cameras  # noqa: F401 - perturbed_pose re-exported
from firmware_sim.turntable import SimTurntable
from firmware_sim.world.chessboard import Chessboard
from firmware_sim.world.scene import BlockSpec, StationWorld, default_lights
from station.camera_model import Intrinsics, Pose
from station.clock import VirtualClock
from station.hardware.turntable import ModbusTurntable


@dataclass
class SimRig:
    station: object  # StationConfig
    clock: VirtualClock
    world: StationWorld
    sim_turntable: SimTurntable
    turntable: ModbusTurntable
    cameras: dict[str, SimCamera]
    true_intrinsics: dict[str, Intrinsics]
    true_poses: dict[str, Pose]
    board: Chessboard
    block: BlockSpec
    panel: object | None = None  # SerialFrontPanel talking to `sim_panel`
    sim_panel: object | None = None  # firmware_sim.panel.SimulatedPanel
    notes: dict = field(default_factory=dict)

    def close(self) -> None:
        try:
            self.turntable.close()
            if self.panel is not None:
                self.panel.close()
        finally:
            self.sim_turntable.close()
            if self.sim_panel is not None:
                self.sim_panel.close()

    def __enter__(self) -> "SimRig":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def lights_facing(station) -> tuple[Light, ...]:
    """The scene's default light strips, moved to the cameras' side of the axis (the
    station file may put the cameras at -z while the scene's defaults face +z)."""
    side = np.sign(np.mean([c.position_mm[2] for c in station.cameras])) or 1.0
    out = []
    for lt in default_lights():
        s, e = list(lt.start), list(lt.end)
        s[2], e[2] = side * abs(s[2]), side * abs(e[2])
        out.append(Light(tuple(s), tuple(e), lt.channel, lt.power, lt.samples, lt.ref_distance_mm))
    return tuple(out)


def build_sim_rig(station, width: int | None = None, height: int | None = None, seed: int = 0,
                  supersample: int = 3, exposure_us: float = 80_000.0, noise_sigma: float = 1.0,
                  board_margin_mm: float | None = None, with_panel: bool = False) -> SimRig:
    """A simulated box for `station` (a StationConfig). `width`/`height` bin the sensors
    (tests use small images); the true cameras are the station's (`sim.seed`); `seed` fixes
    the table's start, the block's placement and the sensor noise."""
    rng = np.random.default_rng(seed)
    clock = VirtualClock()
    tt = station.turntable
    sim_tt = SimTurntable(clock, start_deg=float(rng.uniform(0, 360)), speed_dps=tt.max_speed_dps,
                          accel_dps2=tt.max_accel_dps2)
    url = sim_tt.serve("pty")
    driver = ModbusTurntable(url, tt.unit_id, baudrate=tt.baudrate, timeout_s=max(tt.timeout_s, 0.5),
                             retries=tt.retries, poll_interval_s=tt.poll_interval_s,
                             arrival_tolerance_deg=tt.arrival_tolerance_deg,
                             move_timeout_s=tt.move_timeout_s, clock=clock)
    blk = station.calibration_block
    block = BlockSpec(tuple(blk.size_mm), (blk.position_mm[0] + rng.uniform(-4, 4),
                                           blk.position_mm[1] + rng.uniform(-4, 4)),
                      blk.rotation_deg + rng.uniform(-8, 8))
    world = StationWorld(None, sim_tt.motion, clock, block=block, lights=lights_facing(station),
                         settings=RenderSettings(supersample=supersample))
    world.show_seedling = False
    world.show_block = False
    cal = station.calibration
    sq = float(cal.board_square_mm)
    board = Chessboard(int(cal.board_squares[0]), int(cal.board_squares[1]), sq,
                       board_margin_mm if board_margin_mm is not None else sq, 2.0)
    cams, intr, poses = {}, {}, {}
    truth = true_cameras(station)
    for k, cam in enumerate(station.cameras):
        t = truth[cam.name]
        true = t.at_size(width, height) if width is not None and height is not None else t.intrinsics
        pose = t.pose
        sc = SimCamera(cam.name, world, true, pose, clock, exposure_us=exposure_us,
                       noise_sigma=noise_sigma, seed=seed * 100 + k, sub_instants=1)
        sc.open()
        cams[cam.name], intr[cam.name], poses[cam.name] = sc, true, pose
    rig = SimRig(station, clock, world, sim_tt, driver, cams, intr, poses, board, block)
    if with_panel and station.panel is not None:
        from firmware_sim.panel import SimulatedPanel
        from station.clock import RealClock
        from station.hardware.panel import SerialFrontPanel

        rig.sim_panel = SimulatedPanel(RealClock(), cols=station.panel.width, rows=station.panel.lines).start()
        rig.panel = SerialFrontPanel(rig.sim_panel.url, RealClock(), width=station.panel.width,
                                     lines=station.panel.lines)
        rig.panel.open()
    return rig


def nominal_for(station, cam_name: str, width: int, height: int) -> Intrinsics:
    """The lens/sensor prediction for a camera at the resolution actually grabbed."""
    nom = station.camera(cam_name).nominal_intrinsics()
    return nom if (nom.width, nom.height) == (width, height) else nom.scaled(width, height)


def place_board_upright(rig: SimRig, front_mm: float = 40.0, stand_mm: float = 30.0) -> Pose:
    """Stand the board on the platter (on a `stand_mm` stand) facing the cameras (-z), its
    x edge along the platter's index mark (+x), its face `front_mm` in front of the axis.
    Returns board -> platter rest frame."""
    b = rig.board
    w, _h = b.size_mm
    pose = Pose(np.eye(3), np.array([-(w / 2 - b.margin_mm), b.margin_mm + stand_mm, -front_mm]))
    rig.world.set_board(b, pose, on_platter=True)
    return pose
