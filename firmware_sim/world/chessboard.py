"""The printed chessboard calibration target, as a renderable part with known corners.

The seed station calibrates with a 4 x 5 board of 20 mm squares (Zhang's method); the
simulated board gives the calibration code both the image (a `MeshPart` with crisp
procedural squares) and the truth (`corners_world`) to score itself against.

Board frame (mm): origin at the outer corner of square (0, 0) of the grid, x along the
`squares_x` columns, y along the `squares_y` rows, z into the board, so the printed face
is the plane z = 0 seen from -z and the board's body fills 0 <= z <= thickness. Square
(0, 0) is black, as in OpenCV's pattern images. A board seen upright (board x to the
image's right, y down) gives `findChessboardCorners(img, (squares_x-1, squares_y-1))`
the corners in `inner_corners_board()` order: row by row, x fastest. (OpenCV may report
a board seen upside down in the reverse order; compare both.)

Poses: `pose` is board -> world (X_world = R @ X_board + t), given as an object with
`R` (3,3) and `t` (3,) (e.g. a `station.camera_model.Pose` used as a rigid transform)
or as a 4 x 4 homogeneous matrix. "World" is the frame the part lives in: the station
world for a hand-held board, the platter's rest frame for a board lying on the table.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_sim.world.mesh import LABEL_BOARD, MeshPart

WHITE = np.array([0.85, 0.85, 0.83])
BLACK = np.array([0.03, 0.03, 0.03])
EDGE_GREY = np.array([0.45, 0.45, 0.45])


def rigid(pose) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of a pose given as a 4 x 4 matrix or an object with R and t."""
    if isinstance(pose, np.ndarray) or isinstance(pose, (list, tuple)):
        m = np.asarray(pose, dtype=float)
        if m.shape != (4, 4):
            raise ValueError(f"board pose: a matrix must be 4 x 4, got {m.shape}")
        R, t = m[:3, :3], m[:3, 3]
    else:
        try:
            R, t = np.asarray(pose.R, float), np.asarray(pose.t, float).reshape(3)
        except AttributeError as e:
            raise ValueError(f"board pose: expected a 4x4 matrix or an object with R and t, "
                             f"got {type(pose).__name__}") from e
    if R.shape != (3, 3) or abs(np.linalg.det(R) - 1.0) > 1e-6:
        raise ValueError("board pose: R must be a 3x3 rotation (det 1)")
    return R, t


def box_mesh(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned box as 24 vertices (4 per face, so facets stay flat) and 12 triangles
    wound counter-clockwise seen from outside."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    verts, tris = [], []
    for axis in range(3):
        for side in (0, 1):
            a, b = (axis + 1) % 3, (axis + 2) % 3
            quad = []
            for ua, ub in ((0, 0), (1, 0), (1, 1), (0, 1)):
                p = np.empty(3)
                p[axis] = hi[axis] if side else lo[axis]
                p[a] = hi[a] if ua else lo[a]
                p[b] = hi[b] if ub else lo[b]
                quad.append(p)
            k = len(verts)
            verts.extend(quad)
            if side:
                tris += [(k, k + 1, k + 2), (k, k + 2, k + 3)]
            else:
                tris += [(k, k + 2, k + 1), (k, k + 3, k + 2)]
    return np.array(verts), np.array(tris, np.int32)


@dataclass(frozen=True)
class Chessboard:
    squares_x: int = 5
    squares_y: int = 4
    square_mm: float = 20.0
    margin_mm: float = 10.0
    thickness_mm: float = 2.0

    def __post_init__(self) -> None:
        if self.squares_x < 2 or self.squares_y < 2:
            raise ValueError(f"chessboard needs at least 2 x 2 squares, got {self.squares_x} x {self.squares_y}")
        if self.square_mm <= 0 or self.margin_mm < 0 or self.thickness_mm <= 0:
            raise ValueError("chessboard: square_mm and thickness_mm must be > 0, margin_mm >= 0")

    @property
    def pattern_size(self) -> tuple[int, int]:
        """The (columns, rows) of inner corners, as OpenCV's findChessboardCorners wants."""
        return self.squares_x - 1, self.squares_y - 1

    @property
    def size_mm(self) -> tuple[float, float]:
        """Outer size of the board (width, height) including the margin."""
        return (self.squares_x * self.square_mm + 2 * self.margin_mm,
                self.squares_y * self.square_mm + 2 * self.margin_mm)

    def inner_corners_board(self) -> np.ndarray:
        """((sx-1)*(sy-1), 3) inner corners in the board frame, row by row, x fastest."""
        i, j = np.meshgrid(np.arange(1, self.squares_x), np.arange(1, self.squares_y))
        pts = np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], axis=1) * self.square_mm
        return pts.astype(np.float64)

    def corners_world(self, pose) -> np.ndarray:
        R, t = rigid(pose)
        return self.inner_corners_board() @ R.T + t

    def albedo_board(self, pb: np.ndarray) -> np.ndarray:
        """Albedo at board-frame points: squares on the face, white margin, grey body."""
        s = self.square_mm
        col = np.floor(pb[:, 0] / s)
        row = np.floor(pb[:, 1] / s)
        inside = (col >= 0) & (col < self.squares_x) & (row >= 0) & (row < self.squares_y)
        black = inside & ((col + row) % 2 == 0)
        out = np.tile(WHITE, (len(pb), 1))
        out[black] = BLACK
        face = pb[:, 2] < 1e-3 * self.thickness_mm + 1e-6
        out[~face] = EDGE_GREY
        return out

    def mesh_part(self, pose, rotates_with_table: bool = False, name: str = "board") -> MeshPart:
        """The board as a part whose vertices are already placed by `pose` (board -> frame)."""
        R, t = rigid(pose)
        m = self.margin_mm
        lo = (-m, -m, 0.0)
        hi = (self.squares_x * self.square_mm + m, self.squares_y * self.square_mm + m, self.thickness_mm)
        vb, tris = box_mesh(lo, hi)
        vw = vb @ R.T + t

        return MeshPart(name, LABEL_BOARD, vw, tris, _BoardAlbedo(self, R, t), None, rotates_with_table, True)


class _BoardAlbedo:
    """The board's albedo at placed points (a class, not a closure: picklable, so the
    board can go to a camera's render process, firmware_sim/exposure_worker.py)."""

    def __init__(self, board: "Chessboard", R: np.ndarray, t: np.ndarray) -> None:
        self.board, self.R, self.t = board, R, t

    def __call__(self, points: np.ndarray, tri_ids: np.ndarray) -> np.ndarray:
        return self.board.albedo_board((points - self.t) @ self.R)
