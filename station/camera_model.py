"""Pinhole cameras with OpenCV's distortion model, and the station's frames.

World frame (the station's convention, used by every stage): millimetres, y up along
the turntable axis, origin on the axis at the platter's top surface, so that a potted
seedling's stem rises along +y and the pot rim plane is parallel to xoz. Camera frame:
OpenCV's (x right, y down, z forward). A turntable angle of theta turns the plant by
+theta about +y; the camera seen from the plant's frame is therefore
`pose.compose_turntable(theta)`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def rotation_y(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rotation(axis: str, deg: float) -> np.ndarray:
    """The right-handed rotation by `deg` about "x", "y" or "z"."""
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    if axis == "x":
        return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    if axis == "y":
        return rotation_y(deg)
    if axis == "z":
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    raise ValueError(f"rotation axis must be x, y or z, got {axis!r}")


@dataclass
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)  # k1, k2, p1, p2, k3

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_lens(cls, width: int, height: int, focal_mm: float, pixel_um: float,
                  dist=(0.0, 0.0, 0.0, 0.0, 0.0), principal_offset_px=(0.0, 0.0)) -> "Intrinsics":
        f = focal_mm * 1000.0 / pixel_um
        return cls(width, height, f, f, (width - 1) / 2 + principal_offset_px[0],
                   (height - 1) / 2 + principal_offset_px[1], tuple(float(d) for d in dist))

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """The same lens on a binned / resized sensor."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(width, height, self.fx * sx, self.fy * sy,
                          (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, self.dist)

    def distort_normalized(self, xn: np.ndarray, yn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k1, k2, p1, p2, k3 = (tuple(self.dist) + (0.0,) * 5)[:5]
        r2 = xn * xn + yn * yn
        radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        xd = xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
        yd = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
        return xd, yd

    def project_camera_points(self, pc: np.ndarray) -> np.ndarray:
        """N x 3 camera-frame points -> N x 2 pixel coordinates (u column, v row)."""
        z = pc[:, 2]
        xd, yd = self.distort_normalized(pc[:, 0] / z, pc[:, 1] / z)
        return np.stack([self.fx * xd + self.cx, self.fy * yd + self.cy], axis=1)

    def undistort_pixels(self, uv: np.ndarray, iterations: int = 20) -> np.ndarray:
        """N x 2 pixels -> N x 2 normalized undistorted coordinates (fixed point)."""
        xd = (uv[:, 0] - self.cx) / self.fx
        yd = (uv[:, 1] - self.cy) / self.fy
        x, y = xd.copy(), yd.copy()
        for _ in range(iterations):
            xx, yy = self.distort_normalized(x, y)
            x = x - (xx - xd)
            y = y - (yy - yd)
        return np.stack([x, y], axis=1)

    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "dist": list(self.dist)}

    @classmethod
    def from_dict(cls, d: dict) -> "Intrinsics":
        return cls(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]),
                   float(d["cx"]), float(d["cy"]), tuple(float(x) for x in d["dist"]))


@dataclass
class Pose:
    """World -> camera: X_cam = R @ X_world + t."""

    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @classmethod
    def look_at(cls, eye, target, up=(0.0, 1.0, 0.0)) -> "Pose":
        eye, target, up = (np.asarray(v, dtype=float) for v in (eye, target, up))
        z = target - eye
        z /= np.linalg.norm(z)
        x = np.cross(z, up)  # camera x to the right when world up is image up
        if np.linalg.norm(x) < 1e-9:
            raise ValueError("look_at: view direction parallel to up")
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        return cls(R, -R @ eye)

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t

    def compose_turntable(self, angle_deg: float) -> "Pose":
        """The camera's pose in the plant's frame when the table stands at angle_deg."""
        return Pose(self.R @ rotation_y(angle_deg), self.t.copy())

    def to_camera(self, pw: np.ndarray) -> np.ndarray:
        return pw @ self.R.T + self.t

    def to_dict(self) -> dict:
        return {"R": self.R.tolist(), "t": self.t.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Pose":
        return cls(np.asarray(d["R"], dtype=float), np.asarray(d["t"], dtype=float))


@dataclass
class CameraModel:
    intrinsics: Intrinsics
    pose: Pose

    def project(self, pw: np.ndarray) -> np.ndarray:
        """N x 3 world points -> N x 2 pixels."""
        return self.intrinsics.project_camera_points(self.pose.to_camera(np.asarray(pw, float)))

    def rays(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates -> (origin, unit direction) in world, through the distortion."""
        xy = self.intrinsics.undistort_pixels(np.asarray(uv, float))
        d_cam = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        d_world = d_cam @ self.pose.R  # R^T applied to row vectors
        d_world /= np.linalg.norm(d_world, axis=1, keepdims=True)
        return np.broadcast_to(self.pose.center, d_world.shape).copy(), d_world
