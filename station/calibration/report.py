"""Pictures and a short text for each calibration, stored next to its JSON.

A technician (or whoever reviews a suspicious scan later) should see at a glance what
the routine saw: the detected corners over a frame, where the residuals are large, and
the fitted axis or block drawn over a real view.
"""

from __future__ import annotations

import cv2
import numpy as np

from station.camera_model import CameraModel, Intrinsics


def _bgr(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    return cv2.cvtColor(img[:, :, :3], cv2.COLOR_RGB2BGR)


def _brighten(bgr: np.ndarray) -> np.ndarray:
    hi = float(np.percentile(bgr, 99.5)) or 1.0
    return np.clip(bgr.astype(np.float32) * (220.0 / hi), 0, 255).astype(np.uint8)


def png(bgr: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", bgr)
    if not ok:
        raise ValueError("could not encode the report picture as PNG")
    return buf.tobytes()


def corners_picture(image: np.ndarray, corners: np.ndarray, pattern: tuple[int, int], title: str) -> bytes:
    img = _brighten(_bgr(image))
    cv2.drawChessboardCorners(img, tuple(pattern), corners.astype(np.float32).reshape(-1, 1, 2), True)
    cv2.putText(img, title, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 255, 255), 1, cv2.LINE_AA)
    return png(img)


def residual_picture(size: tuple[int, int], corners: list[np.ndarray], residuals: list[np.ndarray],
                     title: str, gain: float = 100.0) -> bytes:
    """Every kept corner as a dot with its residual drawn `gain` times longer; colour =
    magnitude (green < 0.2 px < yellow < 0.5 px < red)."""
    w, h = size
    s = min(1.0, 900.0 / max(w, h))
    img = np.full((int(h * s) + 1, int(w * s) + 1, 3), 30, np.uint8)
    for c, r in zip(corners, residuals):
        for (u, v), (du, dv) in zip(c, r):
            m = float(np.hypot(du, dv))
            col = (0, 200, 0) if m < 0.2 else (0, 220, 220) if m < 0.5 else (0, 0, 255)
            p0 = (int(u * s), int(v * s))
            p1 = (int((u + gain * du) * s), int((v + gain * dv) * s))
            cv2.line(img, p0, p1, col, 1, cv2.LINE_AA)
            cv2.circle(img, p0, 1, (200, 200, 200), -1)
    cv2.putText(img, title, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(img, f"residuals x{gain:g}", (8, 40), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (180, 180, 180), 1,
                cv2.LINE_AA)
    return png(img)


def per_view_picture(title: str, subtitle: str, rows: list[tuple[str, float, float | None, str]],
                     limit_px: float | None = None, width: int = 900) -> bytes:
    """One bar per view: its residual (px, grey = used, red = dropped), a tick for its
    held-out residual when known, the limit as a line; `rows` = (name, px, held-out px or
    None, "" or why dropped). Lets a reviewer see at a glance which views did not fit."""
    n = max(len(rows), 1)
    bar_h = 14 if n <= 60 else 9
    top, left = 62, 150
    h = top + n * bar_h + 30
    img = np.full((h, width, 3), 30, np.uint8)
    vmax = max([r[1] for r in rows] + [r[2] or 0.0 for r in rows] + [limit_px or 0.0, 1e-6]) * 1.1
    sx = (width - left - 20) / vmax
    for k, (name, px, held, dropped) in enumerate(rows):
        y = top + k * bar_h
        col = (60, 60, 230) if dropped else (170, 170, 170)
        cv2.rectangle(img, (left, y + 2), (left + int(px * sx), y + bar_h - 2), col, -1)
        if held is not None:
            x = left + int(held * sx)
            cv2.line(img, (x, y + 1), (x, y + bar_h - 1), (0, 220, 220), 2)
        cv2.putText(img, name[:22], (6, y + bar_h - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.36,
                    (120, 120, 255) if dropped else (220, 220, 220), 1, cv2.LINE_AA)
    if limit_px:
        x = left + int(limit_px * sx)
        cv2.line(img, (x, top - 4), (x, top + n * bar_h), (0, 0, 255), 1)
        cv2.putText(img, f"limit {limit_px:.2f}", (x + 3, top - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 255), 1,
                    cv2.LINE_AA)
    for i in range(6):
        v = vmax * i / 5
        x = left + int(v * sx)
        cv2.putText(img, f"{v:.2f}", (x - 10, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (180, 180, 180), 1, cv2.LINE_AA)
    cv2.putText(img, title[:110], (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(img, subtitle[:130], (8, 40), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 255, 255), 1, cv2.LINE_AA)
    legend = "bar: residual px (red: dropped)" + ("   yellow tick: held-out residual px"
                                                   if any(r[2] is not None for r in rows) else "")
    cv2.putText(img, legend, (8, 56),
                cv2.FONT_HERSHEY_SIMPLEX, 0.38, (180, 180, 180), 1, cv2.LINE_AA)
    return png(img)


def blank_view(size: tuple[int, int], corners: list[np.ndarray] = ()) -> np.ndarray:
    """A dark frame of the camera's size with detected corners as dots, for calibrations
    made from corner files (no image to draw on)."""
    w, h = size
    img = np.zeros((h, w, 3), np.uint8)
    for c in corners:
        for u, v in np.asarray(c):
            cv2.circle(img, (int(round(u)), int(round(v))), max(1, w // 600), (200, 200, 200), -1)
    return img


def axis_picture(image: np.ndarray, model: CameraModel, centres_world: np.ndarray | None,
                 title: str, height_mm: float = 250.0, radius_mm: float = 150.0) -> bytes:
    """The fitted axis (plant y) and the platter rim circle drawn over a view."""
    img = _brighten(_bgr(image))
    axis = np.array([[0.0, y, 0.0] for y in np.linspace(0.0, height_mm, 40)])
    ang = np.linspace(0, 2 * np.pi, 120)
    rim = np.stack([radius_mm * np.cos(ang), np.zeros_like(ang), radius_mm * np.sin(ang)], 1)
    for pts, col in ((rim, (255, 128, 0)), (axis, (0, 0, 255))):
        uv = model.project(pts)
        keep = np.all(np.isfinite(uv), axis=1)
        cv2.polylines(img, [uv[keep].astype(np.int32).reshape(-1, 1, 2)], False, col, 2, cv2.LINE_AA)
    if centres_world is not None and len(centres_world):
        for u, v in model.project(centres_world):
            cv2.circle(img, (int(u), int(v)), 4, (0, 255, 0), 1, cv2.LINE_AA)
    cv2.putText(img, title, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 255, 255), 1, cv2.LINE_AA)
    return png(img)


def box_picture(image: np.ndarray, intr: Intrinsics, corners_cam: np.ndarray, title: str) -> bytes:
    """The fitted block's 12 edges over a view (corners_cam: (8, 3) in the camera frame,
    ordered as `scale.box_corners`)."""
    img = _brighten(_bgr(image))
    uv = intr.project_camera_points(corners_cam)
    edges = [(0, 1), (1, 3), (3, 2), (2, 0), (4, 5), (5, 7), (7, 6), (6, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
    for a, b in edges:
        cv2.line(img, tuple(int(x) for x in uv[a]), tuple(int(x) for x in uv[b]), (0, 0, 255), 1, cv2.LINE_AA)
    cv2.putText(img, title, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 255, 255), 1, cv2.LINE_AA)
    return png(img)


def text_report(title: str, lines: list[str]) -> bytes:
    return ("\n".join([title, "=" * len(title), *lines]) + "\n").encode("utf-8")
