"""The simulated station box at one instant: platter, seedling, block, board, lights.

Why one object: the simulated cameras, the simulated lights and the simulated turntable
all act on the same physical box. The world reads the turntable's `MotionPlan` (angle
and acceleration history) and the shared clock, so a frame grabbed while the table
moves shows the platter turned and the seedling swaying exactly as the settle logic
will measure it. Rotating parts turn by +angle about +y (X_world = R_y(angle) @ X_rest);
the seedling's sway displacement is applied in its rest frame before that turn.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from firmware_sim.motion import MotionPlan
from firmware_sim.render import Light, Posed, Renderer, RenderResult, RenderSettings, sensor_image
from firmware_sim.world.chessboard import Chessboard, box_mesh
from firmware_sim.world.mesh import LABEL_BLOCK, LABEL_PLATTER, MeshPart
from station.camera_model import CameraModel, Intrinsics, Pose, rotation_y
from station.clock import Clock

PLATTER_RADIUS_MM = 150.0
PLATTER_THICKNESS_MM = 12.0


def default_lights() -> tuple[Light, ...]:
    """The box's strips, symmetric front/back so a camera on either side (+z or -z) sees
    the plant lit: channel 0 the two vertical strips on the left wall (x < 0), channel 1
    the two on the right wall, channel 2 the two across the top."""
    out = []
    for z in (220.0, -220.0):
        out.append(Light((-320.0, 40.0, z), (-320.0, 520.0, z), channel=0, power=0.70, samples=3))
        out.append(Light((320.0, 40.0, z), (320.0, 520.0, z), channel=1, power=0.70, samples=3))
        out.append(Light((-250.0, 620.0, z * 1.2), (250.0, 620.0, z * 1.2), channel=2, power=0.50, samples=3))
    return tuple(out)


def demo_cameras(width: int = 1280, height: int = 916) -> dict[str, CameraModel]:
    """The demo rig's two cameras (front, and oblique from 40 degrees up; 25 mm lenses on a
    3840 x 2748 sensor of 4.3 um pixels scaled to `width` x `height`, mild barrel
    distortion), about 1 m from the axis; a station file overrides."""
    full = Intrinsics.from_lens(3840, 2748, 25.0, 4.3, dist=(-0.10, 0.12, 0.0, 0.0, 0.0))
    intr = full.scaled(width, height)
    front = Pose.look_at((0.0, 190.0, 1000.0), (0.0, 170.0, 0.0))
    oblique = Pose.look_at((0.0, 120.0 + 640.0, 760.0), (0.0, 120.0, 0.0))
    return {"front": CameraModel(intr, front), "oblique": CameraModel(intr, oblique)}


@dataclass(frozen=True)
class BlockSpec:
    """The calibration block of known size (the scale reference), standing on the platter.

    `size_mm` = (x, y, z) extent with y the height; `center_xz` its footprint centre in
    the platter's rest frame; `yaw_deg` its turn about +y."""

    size_mm: tuple[float, float, float] = (40.0, 60.0, 30.0)
    center_xz: tuple[float, float] = (95.0, 55.0)
    yaw_deg: float = -30.0

    def __post_init__(self) -> None:
        if min(self.size_mm) <= 0:
            raise ValueError(f"block size_mm must be positive, got {self.size_mm}")
        reach = np.hypot(*self.center_xz) + 0.5 * np.hypot(self.size_mm[0], self.size_mm[2])
        if reach > PLATTER_RADIUS_MM:
            raise ValueError(f"block at {self.center_xz} with size {self.size_mm} overhangs the "
                             f"platter (radius {PLATTER_RADIUS_MM} mm)")

    def mesh_part(self) -> MeshPart:
        sx, sy, sz = self.size_mm
        vb, tris = box_mesh((-sx / 2, 0.0, -sz / 2), (sx / 2, sy, sz / 2))
        R = rotation_y(self.yaw_deg)
        t = np.array([self.center_xz[0], 0.0, self.center_xz[1]])

        return MeshPart("block", LABEL_BLOCK, vb @ R.T + t, tris, _BlockAlbedo(R, t), None, True, True)


class _BlockAlbedo:
    """The block's printed faces at rest points (a class, not a closure: a part goes to a
    camera's render process by pickle, firmware_sim/exposure_worker.py)."""

    def __init__(self, R: np.ndarray, t: np.ndarray) -> None:
        self.R, self.t = R, t

    def __call__(self, points: np.ndarray, tri_ids: np.ndarray) -> np.ndarray:
        pb = (points - self.t) @ self.R  # block frame, y from 0 (platter) to sy
        face = np.asarray(tri_ids).astype(int) // 2  # box_mesh: 2 triangles per face,
        axis = face // 2  # 2 faces per axis
        a = np.take_along_axis(pb, ((axis + 1) % 3)[:, None], 1)[:, 0]
        b = np.take_along_axis(pb, ((axis + 2) % 3)[:, None], 1)[:, 0]
        return _block_print(a, b, face)


def _hash01(i: np.ndarray, j: np.ndarray, k: np.ndarray) -> np.ndarray:
    """A deterministic pseudo-random value in [0, 1) per integer cell."""
    h = (i.astype(np.int64) * 73856093) ^ (j.astype(np.int64) * 19349663) ^ (k.astype(np.int64) * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFFFF) / 65536.0


def _block_print(a: np.ndarray, b: np.ndarray, face: np.ndarray) -> np.ndarray:
    """Off-white card printed with a speckle of dark dots: features for image matching."""
    cell = 5.0
    ia, ib = np.floor(a / cell), np.floor(b / cell)
    fa, fb = a / cell - ia - 0.5, b / cell - ib - 0.5
    r = _hash01(ia, ib, face)
    dot = (r < 0.35) & (fa * fa + fb * fb < (0.18 + 0.12 * r) ** 2)
    out = np.tile(np.array([0.80, 0.78, 0.70]), (len(a), 1))
    out[dot] = (0.10, 0.10, 0.12)
    return out


def platter_part(radius_mm: float = PLATTER_RADIUS_MM, thickness_mm: float = PLATTER_THICKNESS_MM,
                 segments: int = 128) -> MeshPart:
    """A dark-grey disc, top at y = 0, with matte tick marks near the rim (so a camera can
    see it turn) that stay under the seed paper's background threshold."""
    ang = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([radius_mm * np.cos(ang), np.zeros(segments), radius_mm * np.sin(ang)], axis=1)
    top_c, bot_c = np.zeros((1, 3)), np.array([[0.0, -thickness_mm, 0.0]])
    low = ring + bot_c
    verts = np.concatenate([top_c, ring, ring, low, low, bot_c])
    n = segments
    i = np.arange(n)
    j = (i + 1) % n
    tris = [np.stack([np.zeros(n, int), 1 + j, 1 + i], 1)]  # top, facing +y
    s0, s1 = 1 + n, 1 + 2 * n  # side ring (top copy), side ring (bottom)
    tris.append(np.stack([s0 + i, s0 + j, s1 + j], 1))
    tris.append(np.stack([s0 + i, s1 + j, s1 + i], 1))
    b0, bc = 1 + 3 * n, 1 + 4 * n
    tris.append(np.stack([np.full(n, bc), b0 + i, b0 + j], 1))
    tris = np.concatenate(tris).astype(np.int32)

    return MeshPart("platter", LABEL_PLATTER, verts, tris, _PlatterAlbedo(radius_mm), None, True, True)


class _PlatterAlbedo:
    """The platter's dark grey with its tick marks, index and ring line (a class, not a
    closure: picklable, as _BlockAlbedo)."""

    def __init__(self, radius_mm: float) -> None:
        self.radius_mm = radius_mm

    def __call__(self, points: np.ndarray, tri_ids: np.ndarray) -> np.ndarray:
        radius_mm = self.radius_mm
        out = np.tile(np.array([0.065, 0.065, 0.07]), (len(points), 1))
        # every mark lies on the top face in its outer 30 mm: the angles are worked out
        # there alone (the same values point by point; ~40 % of a fresh frame's platter
        # hits are elsewhere: the side, and the top nearer the pot)
        top = np.flatnonzero(points[:, 1] > -1e-3)
        r = np.hypot(points[top, 0], points[top, 2])
        rim = r > radius_mm - 30
        k, r = top[rim], r[rim]
        th = np.degrees(np.arctan2(points[k, 2], points[k, 0])) % 360.0
        tick = (r > radius_mm - 14) & (r < radius_mm - 4) & (np.abs((th + 7.5) % 15.0 - 7.5) < 0.8)
        index = np.abs(((th + 180) % 360) - 180) < 1.5
        ring_line = np.abs(r - (radius_mm - 20)) < 0.8
        out[k[tick | ring_line]] = (0.15, 0.15, 0.16)
        out[k[index]] = (0.20, 0.19, 0.18)
        return out


class StationWorld:
    """The box's contents and lights; `render(camera, t)` is what a camera sees at t.

    `seedling` is the geometry helper's `Seedling` (its `parts` list of `MeshPart` and
    its `sway_model`); `motion` the turntable's plan (None: the table never turns).
    """

    def __init__(self, seedling=None, motion: MotionPlan | None = None, clock: Clock | None = None,
                 lights: Sequence[Light] | None = None, block: BlockSpec | None = BlockSpec(),
                 board: Chessboard | None = None, settings: RenderSettings | None = None) -> None:
        self.seedling = seedling
        self.motion = motion
        self.clock = clock
        self.lights = tuple(default_lights() if lights is None else lights)
        self.light_on: dict[int, bool] = {lt.channel: True for lt in self.lights}
        self.block = block
        self._platter = platter_part()
        self._block_part = block.mesh_part() if block is not None else None
        self._board_part: MeshPart | None = None
        self.board: Chessboard | None = None
        self.board_pose = None
        self.show_seedling = True
        self.show_block = True
        self.show_platter = True
        self.renderer = Renderer(settings)
        if board is not None:
            self.set_board(board, np.eye(4), on_platter=False)

    # --- scene contents ---------------------------------------------------------------

    def set_board(self, board: Chessboard, pose, on_platter: bool = False) -> None:
        """Place a chessboard: world-fixed (`pose` board -> world, e.g. held in front of a
        camera) or lying on the platter (`pose` board -> platter rest frame; it turns)."""
        self.board, self.board_pose = board, pose
        self._board_part = board.mesh_part(pose, rotates_with_table=on_platter)

    def clear_board(self) -> None:
        self.board = self.board_pose = self._board_part = None

    def board_corners_world(self, t: float | None = None) -> np.ndarray:
        """True inner corners of the placed board in the world frame at time t."""
        if self.board is None:
            raise ValueError("no chessboard placed (call set_board first)")
        pts = self.board.corners_world(self.board_pose)
        if self._board_part.rotates_with_table:
            pts = pts @ rotation_y(self.angle_at(self._time(t))).T
        return pts

    # --- lights (the Lights protocol) -----------------------------------------------

    def set_lights(self, channels: dict[int, bool]) -> None:
        for ch, on in channels.items():
            self.light_on[int(ch)] = bool(on)

    def lights_on(self, channels: Iterable[int]) -> None:
        """Exactly these channels on, the others off (an empty list: the box goes dark)."""
        wanted = {int(c) for c in channels}
        self.light_on = {lt.channel: lt.channel in wanted for lt in self.lights}

    # --- state at an instant ----------------------------------------------------------

    def _time(self, t: float | None) -> float:
        if t is not None:
            return float(t)
        if self.clock is None:
            return 0.0
        return self.clock.now()

    def angle_at(self, t: float) -> float:
        return self.motion.angle_at(t) if self.motion is not None else 0.0

    def sway_at(self, t: float) -> np.ndarray:
        """The seedling's top-of-stem displacement (mm, rest frame) at t."""
        sm = getattr(self.seedling, "sway_model", None) if self.seedling is not None else None
        if sm is None or self.motion is None:
            return np.zeros(3)
        return np.asarray(sm.displacement_mm(t, self.motion.accel_segments()), dtype=float).reshape(3)

    def parts(self) -> list[MeshPart]:
        out = []
        if self.show_platter:
            out.append(self._platter)
        if self.show_block and self._block_part is not None:
            out.append(self._block_part)
        if self.show_seedling and self.seedling is not None:
            out.extend(self.seedling.parts)
        if self._board_part is not None:
            out.append(self._board_part)
        return out

    def state_at(self, t: float | None = None) -> tuple[float, np.ndarray]:
        """(turntable angle, sway vector) at t: two frames with equal state look alike."""
        tt = self._time(t)
        return self.angle_at(tt), self.sway_at(tt)

    def posed(self, t: float | None = None) -> list[Posed]:
        angle, sway = self.state_at(t)
        R = rotation_y(angle)
        seedling_parts = set(id(p) for p in self.seedling.parts) if self.seedling is not None else set()
        out = []
        for p in self.parts():
            v = p.displaced_vertices(sway) if id(p) in seedling_parts else p.vertices
            if p.rotates_with_table and angle != 0.0:
                v = v @ R.T
            out.append(Posed(p, v))
        return out

    # --- rendering --------------------------------------------------------------------

    def scene_at(self, t: float | None = None) -> tuple[list[Posed], tuple[Light, ...], dict[int, bool]]:
        """What a render at t draws: the posed parts and the lights with their state now."""
        return self.posed(t), tuple(self.lights), dict(self.light_on)

    def render_result(self, camera: CameraModel, t: float | None = None) -> RenderResult:
        """Linear radiance plus label / depth / part maps (ground truth for tests, masks)."""
        posed, lights, on = self.scene_at(t)
        return self.renderer.render(posed, camera, lights, on)

    def render(self, camera: CameraModel, t: float | None = None, gain: float = 1.0,
               noise_sigma_dn: float = 0.0, seed: int = 0) -> np.ndarray:
        """An 8-bit RGB image at t (default: the clock's now), optionally with seeded noise."""
        res = self.render_result(camera, t)
        rng = np.random.default_rng(seed) if noise_sigma_dn > 0 else None
        return sensor_image(res.radiance, gain, noise_sigma_dn, rng)
