"""The simulated technician: where a person would hold the board, and the frames that gives.

It walks the image in a 3 x 3 grid while tilting the board left, right, up and down by
35-60 degrees, close enough that the board spans 70-100 % of the image diagonal (the principal point needs it), so
that `station calibrate camera --sim` exercises the same guided capture, rejection and
coverage logic as a real session. A few frames are taken while the board still moves
(motion blur) and a few repeat the last pose, so the rejection paths run too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from station.camera_model import Intrinsics, Pose, rotation


@dataclass
class HeldPose:
    """Board -> camera (X_cam = R X_board + t) and what the technician is doing."""

    pose: Pose
    moving: bool = False  # still moving when the frame is taken: blurred
    cell: tuple[int, int] = (0, 0)
    tilt: str = ""


FILL = (0.7, 1.0)  # board diagonal / image diagonal
TILT_DEG = (35.0, 60.0)
TILTS = ("left", "right", "up", "down")


def technician_poses(intr: Intrinsics, object_points: np.ndarray, n: int, rng: np.random.Generator,
                     board_outline_mm: tuple[float, float] | None = None, blur_every: int = 0,
                     margin_rel: float = 0.04) -> list[HeldPose]:
    """`n` board poses relative to the camera covering the image and the four tilt
    directions. `board_outline_mm` (w, h) is the physical board (for the in-view check);
    default: the corner grid plus one square."""
    lo, hi = object_points.min(axis=0), object_points.max(axis=0)
    centre = (lo + hi) / 2
    sq = float(np.min(np.diff(np.unique(object_points[:, 0])))) if len(np.unique(object_points[:, 0])) > 1 else 20.0
    ow, oh = board_outline_mm or (hi[0] - lo[0] + 2 * sq, hi[1] - lo[1] + 2 * sq)
    outline = np.array([[-ow / 2, -oh / 2, 0], [ow / 2, -oh / 2, 0], [ow / 2, oh / 2, 0], [-ow / 2, oh / 2, 0]]) + [centre[0], centre[1], 0]
    diag_px = float(np.hypot(intr.width, intr.height))
    board_diag = float(np.hypot(ow, oh))
    poses: list[HeldPose] = []
    k = 0
    tries = 0
    while len(poses) < n and tries < 50 * n:
        tries += 1
        cell = (k % 3, (k // 3) % 3)
        tilt = TILTS[k % 4] if k % 5 != 4 else ""
        frac = rng.uniform(FILL[0], FILL[1])
        depth = intr.fx * board_diag / (frac * diag_px)
        hw, hh = 0.6 * intr.fx * ow / depth, 0.6 * intr.fy * oh / depth  # half extents + tilt room
        fu, fv = ((np.array(cell) + 0.5 + rng.uniform(-0.3, 0.3, 2)) / 3).clip(0, 1)
        u = hw + fu * (intr.width - 2 * hw)
        v = hh + fv * (intr.height - 2 * hh)
        mag = rng.uniform(TILT_DEG[0], TILT_DEG[1])
        ry = {"left": -mag, "right": mag}.get(tilt, rng.uniform(-8, 8))
        rx = {"up": -mag, "down": mag}.get(tilt, rng.uniform(-8, 8))
        R = rotation("z", rng.uniform(-25, 25)) @ rotation("y", ry) @ rotation("x", rx)
        xy = intr.undistort_pixels(np.array([[u, v]]))[0]
        P = np.array([xy[0], xy[1], 1.0]) * depth
        t = P - R @ centre
        pc = outline @ R.T + t
        if np.any(pc[:, 2] <= 0):
            continue
        uv = intr.project_camera_points(pc)
        m = margin_rel * np.array([intr.width, intr.height])
        if np.any(uv < m) or np.any(uv > np.array([intr.width, intr.height]) - m):
            continue  # the technician keeps the whole board in view
        moving = bool(blur_every) and len(poses) % blur_every == blur_every - 1
        poses.append(HeldPose(Pose(R, t), moving, cell, tilt))
        k += 1
    if len(poses) < n:
        raise ValueError(f"sim technician: could only place {len(poses)} of {n} board poses in view")
    return poses


def board_pose_in_world(camera_pose: Pose, held: Pose) -> Pose:
    """Board -> world for a board held at `held` (board -> camera) before a camera at
    `camera_pose` (world -> camera): the pose the renderer places the board at."""
    R = camera_pose.R.T @ held.R
    t = camera_pose.R.T @ (held.t - camera_pose.t)
    return Pose(R, t)


class SimTechnician:
    """The `Technician` of the guided capture, in the simulator: before each grab it puts
    the board at its next pose in front of `camera`; every `blur_every`-th frame is taken
    while the board still moves (three renders along a 1.6 mm motion, averaged) and every
    `repeat_every`-th pose repeats the previous one (a duplicate to reject)."""

    def __init__(self, world, camera_pose: Pose, true_intrinsics: Intrinsics, board, n: int,
                 rng: np.random.Generator, blur_every: int = 7, repeat_every: int = 9) -> None:
        self.world = world
        self.camera_pose = camera_pose
        self.board = board
        obj = board.inner_corners_board()
        # the squares (corner grid + one square) in view and filling the image; a wide
        # white margin may stick out, as a technician would let it
        self.poses = technician_poses(true_intrinsics, obj, n, rng)
        self.blur_every, self.repeat_every = blur_every, repeat_every
        self.index = -1
        self.count = 0
        self.current: HeldPose | None = None
        self.moving = False

    def next_pose(self, hint: str = "") -> bool:
        self.count += 1
        repeat = self.repeat_every and self.count % self.repeat_every == 0 and self.current is not None
        if not repeat:
            self.index += 1
            if self.index >= len(self.poses):
                return False
            self.current = self.poses[self.index]
        self.moving = bool(self.blur_every) and self.count % self.blur_every == 0
        self._place(self.current.pose)
        return True

    def _place(self, held: Pose) -> None:
        self.world.set_board(self.board, board_pose_in_world(self.camera_pose, held), on_platter=False)

    def capture(self, camera, timeout_s: float):
        if not self.moving:
            return camera.grab(timeout_s)
        frames = []
        for dx in (-0.8, 0.0, 0.8):
            p = self.current.pose
            self._place(Pose(p.R, p.t + np.array([dx, 0.5 * dx, 0.0])))
            frames.append(camera.grab(timeout_s))
        self._place(self.current.pose)
        img = np.mean([f.image.astype(np.float32) for f in frames], axis=0)
        f = frames[-1]
        f.image = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        f.meta = dict(f.meta, sim_motion_blur=True)
        return f
