"""Chessboard corners: detection, sub-pixel refinement, blur/duplicate rejection, coverage.

The guided capture keeps a pose only if its corners are sharp and it adds something
(a new place in the image or a new tilt), and it tells the technician what is still
missing, so that the solve that follows is well conditioned rather than lucky.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from station.camera_model import Intrinsics


SUBPIX_FRACTION = 0.3  # half window as a fraction of the square: wide = less noise
SUBPIX_MAX_HALF = 11
UPSCALE_BELOW_PX = 1400  # images this small get a second, 2x upscaled search


def inner_pattern(board_squares: tuple[int, int]) -> tuple[int, int]:
    """A board of sx x sy squares has (sx-1) x (sy-1) inner corners."""
    sx, sy = int(board_squares[0]), int(board_squares[1])
    if sx < 3 or sy < 3:
        raise ValueError(f"board_squares: a chessboard needs at least 3 x 3 squares, got {sx} x {sy}")
    return sx - 1, sy - 1


def board_object_points(pattern: tuple[int, int], square_mm: float) -> np.ndarray:
    """(nx*ny, 3) corner coordinates on the board (mm, z = 0), in detection order:
    row-major, nx corners per row, x along a row."""
    nx, ny = pattern
    gx, gy = np.meshgrid(np.arange(nx), np.arange(ny))
    pts = np.stack([gx.ravel(), gy.ravel(), np.zeros(nx * ny)], axis=1) * float(square_mm)
    return pts.astype(np.float64)


def to_gray(image: np.ndarray) -> np.ndarray:
    """RGB/RGBA/gray uint8 (or float 0..1) -> gray uint8."""
    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = np.clip(img * (255.0 if img.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    if img.ndim == 2:
        return img
    if img.ndim == 3 and img.shape[2] in (3, 4):
        return cv2.cvtColor(img[:, :, :3], cv2.COLOR_RGB2GRAY)
    raise ValueError(f"image: expected H x W gray or H x W x 3/4 colour, got shape {img.shape}")


@dataclass
class Detection:
    """One board found in one image."""

    corners: np.ndarray  # (nx*ny, 2) float64 pixels (u, v), canonical order
    pattern: tuple[int, int]
    image_size: tuple[int, int]  # (width, height)
    edge_width_px: float  # median 10-90 % edge width at the corners: large = blurred
    source: str = ""  # file name / frame id, for the report

    @property
    def square_px(self) -> float:
        nx, ny = self.pattern
        c = self.corners.reshape(ny, nx, 2)
        d = np.concatenate([np.linalg.norm(np.diff(c, axis=1), axis=2).ravel(),
                            np.linalg.norm(np.diff(c, axis=0), axis=2).ravel()])
        return float(np.median(d))


def _canonical(gray: np.ndarray, corners: np.ndarray, pattern: tuple[int, int]) -> np.ndarray:
    """One order for one physical board, whichever way OpenCV walked the grid.

    Handedness first (a board seen from the front has grid x cross grid y pointing into
    the image). Then, on boards with an odd total of squares (5 x 4: no 180-degree
    symmetry), corner 0 is the one whose outer diagonal square is black (square (0, 0),
    as printed); on symmetric boards, the end nearest the image's top-left."""
    nx, ny = pattern
    c = corners.reshape(ny, nx, 2)
    if ny > 1 and nx > 1:
        ex, ey = c[0, 1] - c[0, 0], c[1, 0] - c[0, 0]
        if ex[0] * ey[1] - ex[1] * ey[0] < 0:
            c = c[:, ::-1]
    flat = c.reshape(-1, 2)
    if (nx + ny) % 2 == 1 and nx > 1 and ny > 1:
        gi, gj = np.meshgrid(np.arange(nx), np.arange(ny))
        H, _ = cv2.findHomography(np.stack([gi.ravel(), gj.ravel()], 1).astype(np.float64), flat)
        if H is not None:
            probe = np.array([[-0.5, -0.5], [0.5, -0.5], [nx - 0.5, ny - 0.5], [nx - 1.5, ny - 0.5]])
            pts = cv2.perspectiveTransform(probe.reshape(-1, 1, 2), H).reshape(-1, 2)
            h, w = gray.shape
            xi = np.clip(np.rint(pts[:, 0]).astype(int), 0, w - 1)
            yi = np.clip(np.rint(pts[:, 1]).astype(int), 0, h - 1)
            v = cv2.GaussianBlur(gray, (3, 3), 0).astype(float)[yi, xi]
            # start: (-.5,-.5) should be black and (.5,-.5) white; the far end the opposite
            if (v[0] - v[1]) - (v[2] - v[3]) > 0:
                c = c[::-1, ::-1]
        return c.reshape(-1, 2).copy()
    d = flat[-1] - flat[0]
    return flat[::-1].copy() if d[0] + d[1] < 0 else flat.copy()


def edge_width(gray: np.ndarray, corners: np.ndarray, half: int) -> float:
    """Median over corners of contrast / steepest gradient: about 1 px for a sharp
    render, about 2.5 sigma for a Gaussian blur of sigma px."""
    g = gray.astype(np.float32)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    mag = np.hypot(gx, gy)
    h, w = g.shape
    widths = []
    for u, v in corners:
        x0, x1 = max(int(u) - half, 0), min(int(u) + half + 1, w)
        y0, y1 = max(int(v) - half, 0), min(int(v) + half + 1, h)
        patch = g[y0:y1, x0:x1]
        if patch.size < 9:
            continue
        lo, hi = np.percentile(patch, [5, 95])
        gmax = float(mag[y0:y1, x0:x1].max())
        if hi - lo > 1.0 and gmax > 0:
            widths.append((hi - lo) / gmax)
    return float(np.median(widths)) if widths else float("inf")


def _x_corner_score(gray: np.ndarray, H: np.ndarray, gi: np.ndarray, gj: np.ndarray) -> np.ndarray:
    """How much the grid points (gi, gj) (in squares) look like chessboard X-corners:
    about 2 where four alternating squares meet, about 0 at a board's outer edge."""
    offs = np.array([[-0.35, -0.35], [0.35, -0.35], [0.35, 0.35], [-0.35, 0.35]])
    g = np.stack([gi, gj], 1)[:, None, :] + offs[None, :, :]
    pts = cv2.perspectiveTransform(g.reshape(-1, 1, 2).astype(np.float64), H).reshape(-1, 4, 2)
    h, w = gray.shape
    ok = np.all((pts[..., 0] >= 0) & (pts[..., 0] <= w - 1) & (pts[..., 1] >= 0) & (pts[..., 1] <= h - 1), axis=1)
    xi = np.clip(np.rint(pts[..., 0]).astype(int), 0, w - 1)
    yi = np.clip(np.rint(pts[..., 1]).astype(int), 0, h - 1)
    q = cv2.GaussianBlur(gray, (5, 5), 0).astype(np.float64)[yi, xi]  # (K, 4): a b c d around
    a, b, c, d = q.T
    score = (np.abs(a + c - b - d) - np.abs(a - c) - np.abs(b - d)) / np.maximum(
        q.max(axis=1) - q.min(axis=1), 8.0)
    return np.where(ok, score, 0.0)


def _part_of_larger_board(gray: np.ndarray, corners: np.ndarray, pattern: tuple[int, int]) -> str | None:
    """findChessboardCorners happily finds a 4 x 3 grid inside an 8 x 6 board. Look one
    square beyond each side: real X-corners there mean the board is bigger than configured."""
    nx, ny = pattern
    gi, gj = np.meshgrid(np.arange(nx), np.arange(ny))
    H, _ = cv2.findHomography(np.stack([gi.ravel(), gj.ravel()], 1).astype(np.float64), corners)
    if H is None:
        return None
    sides = {"left": (np.full(ny, -1.0), np.arange(ny, dtype=float)),
             "right": (np.full(ny, float(nx)), np.arange(ny, dtype=float)),
             "top": (np.arange(nx, dtype=float), np.full(nx, -1.0)),
             "bottom": (np.arange(nx, dtype=float), np.full(nx, float(ny)))}
    for name, (i, j) in sides.items():
        if np.median(_x_corner_score(gray, H, i, j)) > 1.0:
            return name
    return None


def find_board(image: np.ndarray, pattern: tuple[int, int], source: str = "") -> tuple[Detection | None, str]:
    """(detection, "") or (None, why not) for the board of `pattern` inner corners."""
    gray = to_gray(image)
    pattern = (int(pattern[0]), int(pattern[1]))
    # FAST_CHECK: an image without a board costs milliseconds instead of seconds
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    found, c = cv2.findChessboardCorners(gray, pattern, flags=flags)
    if (not found or c is None) and max(gray.shape) <= UPSCALE_BELOW_PX:
        # small squares (a binned sensor, a far board): the quad finder wants ~15 px squares
        big = cv2.resize(gray, None, fx=2.0, fy=2.0, interpolation=cv2.INTER_CUBIC)
        found, c = cv2.findChessboardCorners(big, pattern, flags=flags)
        if found and c is not None:
            c = (c + 0.5) / 2.0 - 0.5
    if not found or c is None or len(c) != pattern[0] * pattern[1]:
        return None, f"no board of {pattern[0]} x {pattern[1]} inner corners in view"
    side = _part_of_larger_board(gray, c.reshape(-1, 2).astype(np.float64), pattern)
    if side is not None:
        return None, (f"the board in view has more corners than {pattern[0]} x {pattern[1]} (more squares "
                      f"to the {side}): check calibration.board_squares in the station config")
    det = _refine(gray, c, pattern, source)
    return det, ""


def detect_corners(image: np.ndarray, pattern: tuple[int, int], source: str = "") -> Detection | None:
    """Find the board's inner corners to sub-pixel accuracy; None when no board of this
    size is in view (a board of another size is 'no board')."""
    return find_board(image, pattern, source)[0]


def _refine(gray: np.ndarray, c: np.ndarray, pattern: tuple[int, int], source: str) -> Detection:
    c = c.reshape(-1, 2).astype(np.float64)
    rough = Detection(c, tuple(pattern), (gray.shape[1], gray.shape[0]), 0.0, source)
    half = int(np.clip(rough.square_px * SUBPIX_FRACTION, 2, SUBPIX_MAX_HALF))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 0.001)
    refined = cv2.cornerSubPix(gray, c.astype(np.float32).reshape(-1, 1, 2), (half, half), (-1, -1), crit)
    refined = _canonical(gray, refined.reshape(-1, 2).astype(np.float64), pattern)
    return Detection(refined, tuple(pattern), rough.image_size, edge_width(gray, refined, half), source)


def board_tilt_deg(det: Detection, object_points: np.ndarray, intr: Intrinsics) -> tuple[float, float]:
    """(tilt about the image's vertical axis, about its horizontal axis) in degrees, from
    a pose solved with the nominal camera: how obliquely the board is seen."""
    ok, rvec, _t = cv2.solvePnP(object_points, det.corners, intr.K, np.asarray(intr.dist, float))
    if not ok:
        return 0.0, 0.0
    n = cv2.Rodrigues(rvec)[0][:, 2]
    if n[2] < 0:
        n = -n
    return float(np.degrees(np.arctan2(n[0], n[2]))), float(np.degrees(np.arctan2(n[1], n[2])))


@dataclass
class Verdict:
    accepted: bool
    reason: str


@dataclass
class CoverageTracker:
    """Decides which poses to keep and when enough have been kept.

    Sufficient = at least `min_images` poses, every cell of a `grid` over the image
    touched by some board, and at least `min_per_tilt` poses tilted more than
    `min_tilt_deg` in each of the four directions (left, right, up, down).
    """

    image_size: tuple[int, int]
    object_points: np.ndarray
    nominal: Intrinsics
    min_images: int = 15
    grid: tuple[int, int] = (3, 3)
    min_tilt_deg: float = 15.0
    min_per_tilt: int = 2
    max_edge_width_px: float = 3.0
    duplicate_px: float | None = None  # default: 1 % of the image diagonal
    accepted: list[Detection] = field(default_factory=list)
    tilts: list[tuple[float, float]] = field(default_factory=list)
    rejected: list[tuple[str, str]] = field(default_factory=list)  # (source, reason)

    def _dup_px(self) -> float:
        w, h = self.image_size
        return self.duplicate_px if self.duplicate_px is not None else 0.01 * float(np.hypot(w, h))

    def offer(self, det: Detection | None, source: str = "") -> Verdict:
        if det is None:
            v = Verdict(False, "no board in view")
        elif tuple(det.image_size) != tuple(self.image_size):
            v = Verdict(False, f"image is {det.image_size[0]}x{det.image_size[1]}, camera is "
                               f"{self.image_size[0]}x{self.image_size[1]}")
        elif det.edge_width_px > self.max_edge_width_px:
            v = Verdict(False, f"blurred (edges {det.edge_width_px:.1f} px wide > "
                               f"{self.max_edge_width_px:.1f}): hold the board still")
        else:
            dup = min((float(np.mean(np.linalg.norm(a.corners - det.corners, axis=1)))
                       for a in self.accepted), default=np.inf)
            if dup < self._dup_px():
                v = Verdict(False, f"duplicate of a kept pose ({dup:.1f} px apart): move or tilt the board")
            else:
                self.accepted.append(det)
                self.tilts.append(board_tilt_deg(det, self.object_points, self.nominal))
                v = Verdict(True, f"kept pose {len(self.accepted)}")
        if not v.accepted:
            self.rejected.append((source or (det.source if det else ""), v.reason))
        return v

    def cells(self) -> np.ndarray:
        """(rows, cols) counts of kept boards touching each grid cell."""
        gx, gy = self.grid
        w, h = self.image_size
        counts = np.zeros((gy, gx), int)
        for d in self.accepted:
            col = np.clip((d.corners[:, 0] / w * gx).astype(int), 0, gx - 1)
            row = np.clip((d.corners[:, 1] / h * gy).astype(int), 0, gy - 1)
            hit = np.zeros_like(counts, bool)
            hit[row, col] = True
            counts += hit
        return counts

    def tilt_counts(self) -> dict[str, int]:
        t = np.asarray(self.tilts, float).reshape(-1, 2)
        m = self.min_tilt_deg
        return {"left": int((t[:, 0] < -m).sum()), "right": int((t[:, 0] > m).sum()),
                "up": int((t[:, 1] < -m).sum()), "down": int((t[:, 1] > m).sum())}

    def missing(self) -> list[str]:
        """What the technician still has to do, in words (empty = enough)."""
        out = []
        if len(self.accepted) < self.min_images:
            out.append(f"{self.min_images - len(self.accepted)} more poses")
        cells = self.cells()
        names_r = ["top", "middle", "bottom"] if cells.shape[0] == 3 else [f"row{i}" for i in range(cells.shape[0])]
        names_c = ["left", "centre", "right"] if cells.shape[1] == 3 else [f"col{i}" for i in range(cells.shape[1])]
        empty = [f"{names_r[r]}-{names_c[c]}" for r, c in zip(*np.nonzero(cells == 0))]
        if empty:
            out.append("cover " + ", ".join(empty))
        for k, n in self.tilt_counts().items():
            if n < self.min_per_tilt:
                out.append(f"tilt {k} >{self.min_tilt_deg:.0f} deg x{self.min_per_tilt - n}")
        return out

    def sufficient(self) -> bool:
        return not self.missing()

    def coverage(self) -> dict:
        return {"kept": len(self.accepted), "rejected": len(self.rejected),
                "cells": self.cells().tolist(), "tilts": self.tilt_counts(), "missing": self.missing()}

    def text(self) -> str:
        """A small coverage map for the terminal: counts per image cell, then tilts."""
        rows = ["  ".join(f"{n:2d}" if n else " ." for n in r) for r in self.cells()]
        t = self.tilt_counts()
        rows.append(f"kept {len(self.accepted)}/{self.min_images}  tilt L{t['left']} R{t['right']} "
                    f"U{t['up']} D{t['down']}")
        miss = self.missing()
        rows.append("enough: solving" if not miss else "still: " + "; ".join(miss))
        return "\n".join(rows)

    def panel_lines(self, width: int = 20, lines: int = 4) -> list[str]:
        """The same for the front panel's few characters."""
        cells = self.cells()
        covered = int((cells > 0).sum())
        t = self.tilt_counts()
        out = [f"CAL {len(self.accepted)}/{self.min_images} cells {covered}/{cells.size}",
               f"tilt L{t['left']}R{t['right']}U{t['up']}D{t['down']}"]
        miss = self.missing()
        out.append("ENOUGH" if not miss else miss[0])
        if self.rejected:
            out.append(self.rejected[-1][1])
        return [s[:width] for s in out[:lines]]


# --- detections made elsewhere: the corners file (docs/calibration-format.md) -------------

class CornersFileError(ValueError):
    """A corners file that cannot be used; the message names the file and the field."""


def load_corners_file(path, need_angles: bool = False) -> dict:
    """Read `{"pattern": [cols, rows], "square_mm": s, "image_size": [w, h], "views": {name:
    [[u, v], ...]}, "angles_deg": {name: a}}` (inner corners in OpenCV's order). Returns
    {"pattern", "square_mm", "image_size", "detections": [Detection], "angles": {name: a}}."""
    import json
    from pathlib import Path

    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise CornersFileError(f"{p}: cannot read: {e.strerror or e}") from e
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CornersFileError(f"{p}: not a JSON corners file: {e}") from e
    if not isinstance(doc, dict):
        raise CornersFileError(f"{p}: expected a JSON object with pattern, square_mm, image_size, views")

    def pair(key, typ):
        v = doc.get(key)
        if not (isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v)):
            raise CornersFileError(f"{p}: {key}: expected [{'cols, rows' if key == 'pattern' else 'width, height'}]"
                                   f", got {v!r}")
        return tuple(typ(x) for x in v)

    pattern = pair("pattern", int)
    size = pair("image_size", int)
    sq = doc.get("square_mm")
    if not isinstance(sq, (int, float)) or not sq > 0:
        raise CornersFileError(f"{p}: square_mm: expected a positive number, got {sq!r}")
    views = doc.get("views")
    if not isinstance(views, dict) or not views:
        raise CornersFileError(f"{p}: views: expected an object {{view name: [[u, v], ...]}}, got {type(views).__name__}")
    n = pattern[0] * pattern[1]
    dets = []
    for name, pts in views.items():
        try:
            uv = np.asarray(pts, float).reshape(-1, 2)
        except (ValueError, TypeError):
            raise CornersFileError(f"{p}: views.{name}: expected [[u, v], ...] numbers") from None
        if len(uv) != n or not np.all(np.isfinite(uv)):
            raise CornersFileError(f"{p}: views.{name}: expected {n} corners ({pattern[0]} x {pattern[1]}), "
                                   f"got {len(uv)}")
        dets.append(Detection(uv, pattern, size, 1.0, str(name)))
    angles = {}
    if need_angles:
        ang = doc.get("angles_deg")
        if not isinstance(ang, dict):
            raise CornersFileError(f"{p}: angles_deg: expected an object {{view name: encoder angle deg}} for the "
                                   f"turntable")
        for name in views:
            a = ang.get(name)
            if not isinstance(a, (int, float)):
                raise CornersFileError(f"{p}: angles_deg.{name}: expected the encoder angle in degrees, got {a!r}")
            angles[str(name)] = float(a)
    return {"pattern": pattern, "square_mm": float(sq), "image_size": size, "detections": dets, "angles": angles}


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm")


def detect_in_files(folder, pattern: tuple[int, int]) -> tuple[list[Detection], list[str], dict]:
    """Every image file in `folder` (sorted by name): (detections, ["file: why not"],
    {file: image} of the first few kept, for the report)."""
    from pathlib import Path

    import cv2

    d = Path(folder)
    if not d.is_dir():
        raise CornersFileError(f"{d}: not a folder of images")
    files = sorted(f for f in d.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise CornersFileError(f"{d}: no image files ({', '.join(IMAGE_SUFFIXES)})")
    dets, rejected, shown = [], [], {}
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if img is None:
            rejected.append(f"{f.name}: not a readable image")
            continue
        det, why = find_board(img, pattern, source=f.name)
        if det is None:
            rejected.append(f"{f.name}: {why}")
            continue
        dets.append(det)
        if len(shown) < 1:
            shown[f.name] = img
    return dets, rejected, shown


def angle_from_name(name: str) -> float | None:
    """The encoder angle in an image file name: the last number of its stem ('side_042.png'
    -> 42.0, 'side_-15.5.jpg' -> -15.5; a minus is a sign only at the start or after '_',
    '@' or '='), None if there is none."""
    import re
    from pathlib import Path

    nums = re.findall(r"(?:(?<=^)|(?<=[_@=]))-?\d+(?:\.\d+)?|\d+(?:\.\d+)?", Path(name).stem)
    return float(nums[-1]) if nums else None
