"""Waiting out sway: grab frames after a step until the seedling has stopped moving.

The seed station's operators waited by hand after every 5° step because images taken
while the plant still swings ghost and ruin the ground diameter. Here the wait is
measured: consecutive frames of one camera are compared on the foreground (everything
brighter than the black box, the seed paper's background threshold (0,0,0)..(40,45,50)),
by one Lucas-Kanade translation per horizontal band of the plant (see MotionMeter), and
the frame-to-frame motion (px, at the camera's full resolution) must stay below the
profile's threshold for N consecutive frames. `max_wait_s` bounds the wait; running
into it gives a WARNING (logged, returned, recorded in the view's metadata), never a
silent capture. The fixed-delay mode is what ROMI and Horus do (sleep a fixed time),
kept for comparison; it still measures the residual motion at the end.

All waiting goes through the injected clock: on a VirtualClock a settle costs only the
frames it renders, so frames may be grabbed at a reduced resolution (`full_width` turns
their displacements back into full-resolution pixels).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import cv2
import numpy as np

from station.clock import Clock
from station.hardware.protocols import Camera

log = logging.getLogger("station.settle")

BACKGROUND_MAX_RGB = (40, 45, 50)  # the seed paper's dark-box background colour bound


@dataclass
class SettleResult:
    mode: str  # "adaptive" or "fixed"
    settled: bool  # motion went below the threshold (fixed: residual at the end below it)
    settle_time_s: float  # clock time from the start of the wait to the capture decision
    residual_motion_px: float  # max frame-to-frame motion over the last N frames (full-res px)
    frames: int  # frames grabbed for the decision
    warning: str | None = None
    motions_px: list[float] = field(default_factory=list)

    def meta(self) -> dict:
        """The fields a view's metadata records."""
        return {"settle_mode": self.mode, "settle_time_s": round(self.settle_time_s, 4),
                "residual_motion_px": round(self.residual_motion_px, 4), "settle_frames": self.frames,
                "settle_warning": self.warning}


def foreground_mask(image: np.ndarray, background_max=BACKGROUND_MAX_RGB, margin_dn: int = 10) -> np.ndarray:
    """Pixels brighter than the black box in any channel (uint8 0/255).

    The bound is the seed paper's background colour, lowered to the image's own
    background level (its median: most of the frame is box) plus `margin_dn`, so that
    dim needles a darker box shows still count as plant."""
    sample = image[::4, ::4].reshape(-1, 3)
    level = np.median(sample, axis=0) + margin_dn
    bound = np.minimum(np.asarray(background_max, dtype=float), level).astype(np.uint8)
    fg = np.any(image > bound[None, None, :], axis=2)
    return fg.astype(np.uint8) * 255


class MotionMeter:
    """Frame-to-frame motion of the foreground, in pixels of the frames it is fed.

    The foreground's bounding box is cut into horizontal bands (a bending seedling moves
    most at the top, not at all at the pot); each band's translation is one Lucas-Kanade
    solve over the whole band, so thousands of pixels average out the sensor noise that
    defeats tracking single dim needles. The motion is the largest band translation.
    """

    def __init__(self, bands: int = 6) -> None:
        self.bands = bands
        self._prev: np.ndarray | None = None

    def reset(self) -> None:
        self._prev = None

    def feed(self, image: np.ndarray) -> float | None:
        """Motion between the previous frame and this one (None for the first frame)."""
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        prev, self._prev = self._prev, gray
        if prev is None or prev.shape != gray.shape:
            return None
        return band_motion(prev, gray, foreground_mask(image), self.bands)


def band_motion(prev: np.ndarray, cur: np.ndarray, mask: np.ndarray, bands: int = 6) -> float:
    """Largest translation (px) of `bands` horizontal bands of the foreground box."""
    ys, xs = np.nonzero(mask)
    if len(ys) < 8:
        return 0.0  # nothing in view that could move
    y0, y1, x0, x1 = ys.min(), ys.max(), xs.min(), xs.max()
    h, w = cur.shape
    step = (y1 - y0 + 1) / bands
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 0.001)
    worst = 0.0
    for i in range(bands):
        a, b = int(y0 + i * step), int(y0 + (i + 1) * step)
        sub = mask[a:max(b, a + 1), x0:x1 + 1]
        if not sub.any():
            continue
        sy, sx = np.nonzero(sub)
        cx, cy = float(sx.mean() + x0), (a + b) / 2.0
        half = max(abs(sx.min() + x0 - cx), abs(sx.max() + x0 - cx))
        win_w = min(int(2 * half + 9), w - 1) | 1
        win_h = min(int(b - a + 5), h - 1) | 1
        if win_w < 3 or win_h < 3:
            continue
        p = np.array([[[cx, cy]]], np.float32)
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p, None, winSize=(win_w, win_h), maxLevel=2,
                                              criteria=crit)
        if st is None or st[0, 0] != 1:
            return float("inf")  # the band could not be followed: it moved a lot
        worst = max(worst, float(np.linalg.norm(nxt - p)))
    return worst


def wait_settled(camera: Camera | Sequence[Camera], clock: Clock, threshold_px: float, consecutive: int,
                 frame_interval_s: float, max_wait_s: float, full_width: int | Sequence[int] | None = None,
                 grab_timeout_s: float = 2.0, should_abort: Callable[[], bool] | None = None,
                 meter: MotionMeter | None = None, min_span_s: float = 0.3,
                 max_gap_s: float = 1.0) -> SettleResult:
    """Wait until `consecutive` motion samples in a row are below `threshold_px`.

    One sample is the motion between two back-to-back frames (`frame_interval_s` apart;
    px at `full_width`, narrower frames are scaled up). The samples that decide must
    span at least `min_span_s`: a swinging stem is slow at its turning points, and N
    back-to-back frames there would pass for settled. While the motion is far above
    the threshold, samples are spaced further apart (up to `max_gap_s`): the swing
    decays on its own and every settle frame costs bus time (or a render). Ends with a
    warning at `max_wait_s`, or "aborted" when `should_abort()` says so.

    With several cameras (and their full widths), samples take turns between them: one
    camera cannot see a stem swinging along its line of sight, and the N deciding
    samples then come from more than one direction at no extra frames.
    """
    cams = list(camera) if isinstance(camera, (list, tuple)) else [camera]
    widths = list(full_width) if isinstance(full_width, (list, tuple)) else [full_width] * len(cams)
    meter = meter or MotionMeter()
    t0 = clock.now()
    motions: list[float] = []
    times: list[float] = []
    frames = 0
    next_t = t0
    base_gap = max(min_span_s / max(consecutive - 1, 1) - frame_interval_s, 0.0)
    while True:
        meter.reset()
        m = None
        k = len(motions) % len(cams)
        for _ in range(2):
            wait = next_t - clock.now()
            if wait > 0:
                clock.sleep(wait)
            frame = cams[k].grab(grab_timeout_s)
            frames += 1
            next_t = max(next_t + frame_interval_s, clock.now())
            m = meter.feed(frame.image)
        m = float(m) * _scale(widths[k], frame.image)
        elapsed = clock.now() - t0
        motions.append(m)
        times.append(elapsed)
        recent = motions[-consecutive:]
        if (len(recent) == consecutive and max(recent) < threshold_px
                and times[-1] - times[-consecutive] >= min_span_s - 1e-9):
            return SettleResult("adaptive", True, elapsed, max(recent), frames, None, motions)
        if should_abort is not None and should_abort():
            return SettleResult("adaptive", False, elapsed, max(recent), frames, "aborted", motions)
        if elapsed >= max_wait_s:
            residual = max(recent)
            warning = (f"still moving after {elapsed:.2f} s (max wait {max_wait_s:g} s): residual motion "
                       f"{residual:.2f} px > threshold {threshold_px:g} px; captured anyway")
            log.warning("settle: %s", warning)
            return SettleResult("adaptive", False, elapsed, residual, frames, warning, motions)
        gap = base_gap
        if m > 1.5 * threshold_px:
            ratio = m / threshold_px if math.isfinite(m) else 100.0
            gap = max(gap, min(max_gap_s, 0.4 * math.log(ratio) + base_gap))
        gap = min(gap, max(t0 + max_wait_s - next_t - frame_interval_s, 0.0))
        next_t += gap


def _scale(full_width: int | None, image: np.ndarray) -> float:
    return 1.0 if not full_width else full_width / image.shape[1]


def wait_fixed(clock: Clock, delay_s: float, camera: Camera | None = None, threshold_px: float = math.inf,
               full_width: int | None = None, frame_interval_s: float = 0.05, grab_timeout_s: float = 2.0,
               meter: MotionMeter | None = None) -> SettleResult:
    """Sleep `delay_s`; with a camera, measure the residual motion over two frames at the end
    (the last frame is taken at t0 + delay_s), and warn if it is above `threshold_px`."""
    t0 = clock.now()
    if camera is None:
        clock.sleep(delay_s)
        return SettleResult("fixed", True, clock.now() - t0, math.nan, 0, None, [])
    meter = meter or MotionMeter()
    meter.reset()
    first = max(delay_s - frame_interval_s, 0.0)
    clock.sleep(first)
    meter.feed(camera.grab(grab_timeout_s).image)
    rest = t0 + delay_s - clock.now()
    if rest > 0:
        clock.sleep(rest)
    image = camera.grab(grab_timeout_s).image
    m = meter.feed(image)
    residual = (m or 0.0) * _scale(full_width, image)
    warning = None
    if residual >= threshold_px:
        warning = f"fixed delay {delay_s:g} s: residual motion {residual:.2f} px >= threshold {threshold_px:g} px"
        log.warning("settle: %s", warning)
    return SettleResult("fixed", warning is None, clock.now() - t0, residual, 2, warning, [residual])
