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
import dataclasses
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
    mode: str  # "adaptive", "fixed" or "predictive"
    settled: bool  # motion went below the threshold (fixed: residual at the end below it)
    settle_time_s: float  # clock time from the start of the wait to the capture decision
    residual_motion_px: float  # max frame-to-frame motion over the last N frames (full-res px)
    frames: int  # frames grabbed for the decision
    warning: str | None = None
    motions_px: list[float] = field(default_factory=list)
    fit: "SwayFit | None" = None  # predictive: the damped oscillation fitted to this view's frames
    watch: int | None = None  # predictive: the camera (index) that saw the largest swing
    identified: bool = False  # predictive: the fit found frequency and damping itself (no prior used)

    def meta(self) -> dict:
        """The fields a view's metadata records."""
        out = {"settle_mode": self.mode, "settle_time_s": round(self.settle_time_s, 4),
               "residual_motion_px": round(self.residual_motion_px, 4), "settle_frames": self.frames,
               "settle_warning": self.warning}
        if self.fit is not None:
            out.update({"sway_freq_hz": round(self.fit.freq_hz, 4), "sway_damping": round(self.fit.damping_ratio, 4),
                        "sway_amplitude_px": round(self.fit.amplitude_px, 4)})
        return out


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


# --- predictive settle: fit the swing, capture when its envelope is below the threshold ---

@dataclass(frozen=True)
class SwayEstimate:
    """A seedling's sway mode as identified from settle frames (carried from view to view)."""

    freq_hz: float  # natural frequency
    damping_ratio: float
    amplitude_px: float = math.nan  # displacement envelope at the end of the identifying move
    rms_px: float = math.nan  # the tracker's noise: fit residual (pooled over the views fitted so far)
    frames: int = 0
    noise_dof: float = 0.0  # degrees of freedom behind rms_px (0: rms_px is one fit's, uncorrected)

    def pooled(self, fit: "SwayFit") -> "SwayEstimate":
        """This estimate with a later view's fit residuals pooled into `rms_px`: the tracker's
        noise grows with the swing it follows (0.05 px on a still crown, 0.08-0.12 px on a
        swinging one at 160 px settle frames), and a short view's own residuals, a few
        degrees of freedom, understate it."""
        if fit.dof <= 0 or not math.isfinite(fit.rss):
            return self
        rss0 = self.rms_px**2 * self.noise_dof if self.noise_dof > 0 and math.isfinite(self.rms_px) else 0.0
        dof = self.noise_dof + fit.dof
        return dataclasses.replace(self, rms_px=math.sqrt((rss0 + fit.rss) / dof), noise_dof=dof)

    @property
    def sigma(self) -> float:
        return self.damping_ratio * 2 * math.pi * self.freq_hz

    @property
    def omega_d(self) -> float:
        return 2 * math.pi * self.freq_hz * math.sqrt(1 - self.damping_ratio**2)


class CrownTracker:
    """Signed displacement (px) of the crown and stem tip against the first frame fed.

    The part of a seedling that swings is its top: the pot and the stem's base do not
    move, and a window that includes them dilutes the motion. So one Lucas-Kanade
    translation is solved over the top `top_fraction` of the plant's foreground box
    (rows, and the columns the plant fills there), against the reference frame; every
    later frame's displacement is signed and absolute, which a damped-oscillation fit
    needs (frame-to-frame magnitudes lose the phase)."""

    def __init__(self, top_fraction: float = 1 / 6) -> None:
        self.top_fraction = top_fraction
        self._ref: np.ndarray | None = None
        self._p: np.ndarray | None = None
        self._win = (3, 3)
        self._last = np.zeros(2, np.float32)

    def reset(self) -> None:
        self._ref = None

    def feed(self, image: np.ndarray) -> np.ndarray | None:
        """(dx, dy) of the crown since the reference frame, px of this frame; None for the
        first frame (it becomes the reference) or when no plant is in view."""
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        if self._ref is None or self._ref.shape != gray.shape:
            mask = foreground_mask(image)
            ys, xs = np.nonzero(mask)
            if len(ys) < 8:
                return None
            y0, y1 = ys.min(), ys.min() + max(int((ys.max() - ys.min() + 1) * self.top_fraction), 2)
            sel = (ys >= y0) & (ys <= y1)
            x0, x1 = xs[sel].min(), xs[sel].max()
            h, w = gray.shape
            self._p = np.array([[[(x0 + x1) / 2.0, (y0 + y1) / 2.0]]], np.float32)
            self._win = (min(int(x1 - x0 + 9), w - 1) | 1, min(int(y1 - y0 + 9), h - 1) | 1)
            self._ref = gray
            self._last = np.zeros(2, np.float32)
            return None
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
        guess = self._p + self._last[None, None, :]
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(self._ref, gray, self._p, guess.copy(), winSize=self._win,
                                              maxLevel=2, criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        if st is None or st[0, 0] != 1:
            return np.array([math.inf, math.inf])
        self._last = (nxt - self._p)[0, 0]
        return self._last.astype(float)


@dataclass
class SwayFit:
    """d(t) = c + e^{-σt} (a cos ω_d t + b sin ω_d t), per camera and image axis (one mode:
    frequency and damping shared, offset, amplitude and phase per camera)."""

    freq_hz: float
    damping_ratio: float
    coefs: list  # per camera: (3, 2) array of c, a, b per axis (px, full resolution)
    rms_px: float
    t_ref: float  # time origin of the model
    samples: int = 0
    amp_sd_unit: tuple = ()  # per camera: standard deviation of the amplitude per px of tracker noise
    amp_var_unit: tuple = ()  # per camera: the noise's mean contribution to amplitude², per axis, per px²
    rss: float = math.nan  # residual sum of squares (px²)
    dof: float = 0.0  # residual degrees of freedom (samples x axes - fitted parameters)

    def amplitudes_debiased_px(self, noise_px: float) -> list[float]:
        """Per camera, the amplitude less what the tracker's noise adds to it: √(a² + b²) of
        noisy a, b is biased up (on average by noise² x tr of their covariance, per axis), and
        on a still crown or an axis the swing hardly moves, the fitted amplitude is mostly
        that bias."""
        amps = self.amplitudes_px()
        var = list(self.amp_var_unit) + [0.0] * (len(amps) - len(self.amp_var_unit))
        axes = self.coefs[0].shape[1] if self.coefs else 1
        return [math.sqrt(max(a * a - axes * noise_px**2 * v, 0.0)) if math.isfinite(v) else a
                for a, v in zip(amps, var)]

    def amplitude_bound_px(self, noise_px: float, k: float) -> float:
        """Upper confidence bound of the displacement envelope at t_ref (worst camera): the
        amplitude, less the noise's bias, + k x its standard deviation for tracker noise
        `noise_px` (a burst of frames over a small part of a period leaves the amplitude
        poorly determined)."""
        amps = self.amplitudes_debiased_px(noise_px)
        sds = list(self.amp_sd_unit) + [0.0] * (len(amps) - len(self.amp_sd_unit))
        # (a camera with under 3 frames has no amplitude of its own: offset only, skipped)
        return max((a + k * noise_px * s for a, s in zip(amps, sds) if math.isfinite(s)), default=0.0)

    @property
    def sigma(self) -> float:
        return self.damping_ratio * 2 * math.pi * self.freq_hz

    def amplitudes_px(self) -> list[float]:
        """Displacement envelope at t_ref, per camera (px)."""
        return [float(np.sqrt((c[1:] ** 2).sum())) for c in self.coefs]

    @property
    def amplitude_px(self) -> float:
        return max(self.amplitudes_px(), default=0.0)

    def envelope_px(self, t: float, interval_s: float, noise_px: float = 0.0, k: float = 0.0) -> float:
        """Motion over `interval_s` at time t, the envelope of the worst camera: velocity
        envelope x interval, the quantity the settle threshold is set on (with `k` > 0:
        its upper confidence bound, see amplitude_bound_px)."""
        w = 2 * math.pi * self.freq_hz
        amp = self.amplitude_bound_px(noise_px, k) if k > 0 or noise_px > 0 else self.amplitude_px
        return amp * math.exp(-self.sigma * max(t - self.t_ref, 0.0)) * w * interval_s

    def predict(self, cam: int, t) -> np.ndarray:
        tt = np.atleast_1d(np.asarray(t, float)) - self.t_ref
        return _basis(tt, self.freq_hz, self.damping_ratio) @ self.coefs[cam]

    def time_below(self, threshold_px: float, interval_s: float, noise_px: float = 0.0, k: float = 0.0) -> float:
        """When the envelope (its upper bound with `k` > 0) falls below `threshold_px`
        (t_ref if it already is)."""
        e0 = self.envelope_px(self.t_ref, interval_s, noise_px, k)
        if e0 <= threshold_px:
            return self.t_ref
        if self.sigma <= 0:
            return math.inf
        return self.t_ref + math.log(e0 / threshold_px) / self.sigma

    def estimate(self) -> SwayEstimate:
        noise = math.sqrt(self.rss / self.dof) if self.dof > 0 and math.isfinite(self.rss) else self.rms_px
        return SwayEstimate(self.freq_hz, self.damping_ratio, self.amplitude_px, noise, self.samples,
                            max(self.dof, 0.0))


def _basis(tt: np.ndarray, freq_hz: float, zeta: float) -> np.ndarray:
    w = 2 * math.pi * freq_hz
    wd = w * math.sqrt(max(1 - zeta**2, 1e-9))
    e = np.exp(-zeta * w * tt)
    return np.stack([np.ones_like(tt), e * np.cos(wd * tt), e * np.sin(wd * tt)], axis=1)


def _linear_fit(groups, freq_hz: float, zeta: float, with_sd: bool = False):
    """Offset, amplitude and phase per group for a given mode: (coefs, rss, residuals),
    and with `with_sd` per group the amplitude's standard deviation per unit noise (the
    largest of the (a, b) block of (AᵀA)⁻¹: the direction the frames pin down worst) and
    that block's trace (what unit noise adds to a² + b² on average, per axis)."""
    coefs, res, sds, vs = [], [], [], []
    for tt, d in groups:
        a = _basis(tt, freq_hz, zeta)
        sd = var = math.inf
        if len(tt) >= 3:
            ata = a.T @ a + 1e-12 * np.eye(3)
            try:  # normal equations: a 3 x 3 solve (the grid search makes hundreds)
                coef = np.linalg.solve(ata, a.T @ d)
                if with_sd:
                    block = np.linalg.inv(ata)[1:, 1:]
                    sd = math.sqrt(max(float(np.linalg.eigvalsh(block)[-1]), 0.0))
                    var = max(float(np.trace(block)), 0.0)
            except np.linalg.LinAlgError:
                coef, *_ = np.linalg.lstsq(a, d, rcond=None)
        else:  # too few samples for this camera: offset only
            coef = np.zeros((3, d.shape[1]))
            coef[0] = d.mean(axis=0) if len(d) else 0.0
        coefs.append(coef)
        sds.append(sd)
        vs.append(var)
        res.append((d - a @ coef).ravel())
    r = np.concatenate(res) if res else np.zeros(0)
    if with_sd:
        return coefs, float((r**2).sum()), r, tuple(sds), tuple(vs)
    return coefs, float((r**2).sum()), r


def _grid_rss(groups, fs: np.ndarray, zs: np.ndarray) -> np.ndarray:
    """Residual sum of squares of the linear fit for every (f, ζ) of a grid at once
    (batched 3 x 3 normal equations), flattened f-major."""
    ff, zz = np.meshgrid(fs, zs, indexing="ij")
    w = (2 * np.pi * ff).ravel()[:, None]
    z = zz.ravel()[:, None]
    wd = w * np.sqrt(1 - z**2)
    total = np.zeros(w.shape[0])
    for tt, d in groups:
        if len(tt) < 3:
            total += ((d - d.mean(axis=0)) ** 2).sum() if len(d) else 0.0
            continue
        e = np.exp(-z * w * tt[None, :])
        a = np.stack([np.ones_like(e), e * np.cos(wd * tt[None, :]), e * np.sin(wd * tt[None, :])], axis=2)
        ata = np.einsum("gni,gnj->gij", a, a) + 1e-12 * np.eye(3)
        atd = np.einsum("gni,nk->gik", a, d)
        coef = np.linalg.solve(ata, atd)
        r = d[None] - np.einsum("gni,gik->gnk", a, coef)
        total += (r**2).sum(axis=(1, 2))
    return total


DAMPING_PRIOR = (0.06, 0.02)  # default of settle.damping_prior / _sd: the population's 0.05-0.07
FREQ_RANGE_HZ = (0.5, 25.0)  # searched when the seedling's frequency is not known yet
IDENTIFY_PERIODS = 2.5  # periods of the swing watched before its frequency and damping are trusted
MAX_SWAY_HZ = 15.0  # stiffest seedling expected (the massoniana population tops out near 11 Hz)
FIT_CONFIDENCE = 1.0  # standard deviations of the fitted amplitude the capture decision allows for


def fit_sway(samples, prior: SwayEstimate | None = None, t_ref: float = 0.0,
             freq_range_hz: tuple[float, float] = FREQ_RANGE_HZ,
             damping_prior: tuple[float, float] | None = DAMPING_PRIOR) -> SwayFit | None:
    """Least-squares damped oscillation through each camera's (times, (dx, dy)) samples.

    `samples` is one (times, displacements) pair per camera (or a single pair). With a
    prior (the seedling's identified mode) only offset, amplitude and phase are fitted
    (linear: a few frames suffice); without, frequency and damping come from a grid
    search over (f, ζ) (log-spaced frequencies over `freq_range_hz`, then two finer grids
    around the best), the linear part solved at every point (variable projection), and
    refined by least squares with `damping_prior` (mean, spread of ζ; see _refine).
    Either way the fit carries its amplitude's standard deviation per unit noise
    (`amp_sd_unit`). Samples need not be evenly spaced."""
    if len(samples) == 2 and not isinstance(samples[0], tuple):
        samples = [samples]
    groups = []
    for times, disp in samples:
        t = np.asarray(times, float)
        d = np.asarray(disp, float).reshape(len(t), -1)
        ok = np.all(np.isfinite(d), axis=1)
        groups.append((t[ok] - t_ref, d[ok]))
    n = sum(len(g[0]) for g in groups)
    if n < 4:
        return None
    size = sum(g[1].size for g in groups)
    # fitted parameters: offset, amplitude and phase per camera and axis (offset only for a
    # camera with under 3 samples), and frequency and damping when identifying
    params = sum((3 if len(g[0]) >= 3 else 1) * g[1].shape[1] for g in groups) + (0 if prior is not None else 2)
    if prior is not None:
        coefs, rss, _, sds, vs = _linear_fit(groups, prior.freq_hz, prior.damping_ratio, with_sd=True)
        return SwayFit(prior.freq_hz, prior.damping_ratio, coefs, math.sqrt(rss / size), t_ref, n, sds, vs, rss,
                       size - params)
    if n < 8:
        return None
    lo, hi = freq_range_hz
    fs, zs = np.geomspace(lo, hi, 200), np.array([0.02, 0.05, 0.1, 0.2, 0.4])
    for _ in range(3):  # coarse grid, then two finer ones around the best point
        rss = _grid_rss(groups, fs, zs)
        k = int(np.argmin(rss))
        f, z = float(fs[k // len(zs)]), float(zs[k % len(zs)])
        fstep = float(fs[1] / fs[0]) if len(fs) > 1 else 1.01
        fs = f * np.geomspace(1 / fstep, fstep, 15)
        zs = np.clip(z * np.geomspace(0.5, 2.0, 15), 0.003, 0.6)
    f, z = _refine(groups, f, z, (lo, hi), damping_prior)
    coefs, rss, _, sds, vs = _linear_fit(groups, f, z, with_sd=True)
    return SwayFit(f, z, coefs, math.sqrt(rss / size), t_ref, n, sds, vs, rss, size - params)


def _refine(groups, f: float, z: float, freq_range_hz: tuple[float, float],
            damping_prior: tuple[float, float] | None = DAMPING_PRIOR) -> tuple[float, float]:
    """Least-squares (f, ζ) from the grid's best point (scipy's trust-region solver over
    the variable projection's residuals), with a prior on ζ (a MAP estimate).

    A step's frames span a few periods of a swing often barely above the tracker's noise:
    the frequency comes out within a few percent, but the damping alone (which sets when
    the predicted envelope crosses the threshold, and a shaper's amplitudes) came out
    anywhere from 0.006 to 0.16 on seedlings whose true damping is 0.05-0.07. The prior
    term, (ζ - mean) / spread in units of the fit's noise, leaves a clear swing's
    damping to its data and pulls a faint one's towards the population's."""
    from scipy.optimize import least_squares

    lo, hi = freq_range_hz
    _, rss, r0 = _linear_fit(groups, f, z)
    noise = math.sqrt(max(rss, 1e-12) / max(sum(g[1].size for g in groups), 1))
    # the tracker's errors are correlated from frame to frame (the same texture, the same
    # sub-pixel bias): the frames carry fewer independent samples than they number, and
    # the prior's weight is raised to match (AR(1) effective sample size)
    weight = math.sqrt(_correlation_inflation(groups, r0))

    def resid(p):
        r = _linear_fit(groups, math.exp(p[0]), p[1])[2]
        if damping_prior is None:
            return r
        return np.append(r, weight * noise * (p[1] - damping_prior[0]) / damping_prior[1])

    x0 = [math.log(f), z]
    try:
        sol = least_squares(resid, x0, bounds=([math.log(lo), 0.002], [math.log(hi), 0.7]), x_scale=[0.01, 0.01],
                            diff_step=1e-4, max_nfev=60)
    except (ValueError, np.linalg.LinAlgError):
        return f, z
    if not sol.success and sol.cost > 0.5 * float((resid(x0) ** 2).sum()):
        return f, z
    return float(math.exp(sol.x[0])), float(sol.x[1])


def _correlation_inflation(groups, residuals: np.ndarray, most: float = 100.0) -> float:
    """n / n_eff of a fit's residuals: (1 + ρ) / (1 - ρ) with ρ their lag-one
    autocorrelation within each camera's series and axis (1 for white noise)."""
    num = den = 0.0
    i = 0
    for _, d in groups:
        r = residuals[i:i + d.size].reshape(d.shape)
        i += d.size
        if len(r) >= 3:
            num += float((r[1:] * r[:-1]).sum())
            den += float((r**2).sum())
    rho = min(max(num / den, 0.0), 0.999) if den > 0 else 0.0
    return min((1 + rho) / (1 - rho), most)


def wait_predictive(camera: Camera | Sequence[Camera], clock: Clock, threshold_px: float, frame_interval_s: float,
                    max_wait_s: float, full_width: int | Sequence[int] | None = None,
                    prior: SwayEstimate | None = None, watch: int | None = None, grab_timeout_s: float = 2.0,
                    should_abort: Callable[[], bool] | None = None, identify_span_s: float = 0.3,
                    burst_frames: int = 4, min_rms_px: float = 0.02,
                    max_freq_hz: float = MAX_SWAY_HZ, margin: float = 1.0,
                    identify_periods: float = IDENTIFY_PERIODS,
                    damping_prior: tuple[float, float] | None = DAMPING_PRIOR,
                    confidence: float = FIT_CONFIDENCE) -> SettleResult:
    """Fit the swing and capture as soon as its fitted envelope is below the threshold.

    The crown's signed displacement (CrownTracker, px at `full_width`) is sampled at the
    cameras' own frame rate (they should run fast enough for the stiffest seedling:
    a sample interval well under a quarter of its period) and fitted with a damped
    oscillation (fit_sway). The threshold is the motion between frames
    `frame_interval_s` apart, as for the adaptive mode, so the fitted envelope is
    compared as velocity envelope x `frame_interval_s`.

    - Without a `prior` (the seedling's first step) the frames come back to back, from
      every camera in turn, until they span `identify_span_s` and `identify_periods`
      periods of the fitted frequency: that fit identifies frequency and damping (`fit`;
      `damping_prior`: mean and spread of ζ, see _refine).
    - With one, `burst_frames` frames of the `watch` camera fit offset, amplitude and
      phase; then frames come every quarter period (of each camera) until the
      predicted crossing, each refitting.
    The crossing is that of the envelope's upper confidence bound: the amplitude, less the
    noise's bias, plus `confidence` standard deviations (for the tracker's noise: the
    prior's rms, pooled over the seedling's views, or this view's own, and at least
    `min_rms_px`; a short burst pins the amplitude down badly). The capture
    needs one more frame at or after the predicted instant that agrees with the fit
    (within 3 x that noise) and, refitted, is still below the threshold: the next frame
    confirms. `max_wait_s` ends in a warning.
    `margin` (<= 1) lowers the threshold the fit must reach: the crown moves less than
    the stem tip, whose motion blurs the image most.
    Aliasing: settle frames whose Nyquist limit (per camera) is below `max_freq_hz`, the
    stiffest sway expected, give a warning (such a swing would be seen at a false, slower
    frequency), and so does a fit near the Nyquist limit."""
    cams = list(camera) if isinstance(camera, (list, tuple)) else [camera]
    widths = list(full_width) if isinstance(full_width, (list, tuple)) else [full_width] * len(cams)
    order = list(range(len(cams))) if prior is None or watch is None else [int(watch) % len(cams)]
    trackers = [CrownTracker() for _ in cams]
    times: list[list[float]] = [[] for _ in cams]
    disps: list[list[np.ndarray]] = [[] for _ in cams]
    t0 = clock.now()
    frames = 0
    next_t = t0
    pending = False  # the next frame is the one that confirms (or not) the predicted crossing
    pinned = False  # (no prior) the frequency is pinned down: the frames may thin out
    fit = prev = None
    prev_noise = min_rms_px
    warning = None
    while True:
        wait = next_t - clock.now()
        if wait > 0:
            clock.sleep(wait)
        c = order[frames % len(order)]
        frame = cams[c].grab(grab_timeout_s)
        frames += 1
        d = trackers[c].feed(frame.image)
        d = np.zeros(2) if d is None else np.asarray(d, float)  # the reference: 0 at its own instant
        ts = float(frame.timestamp) - t0
        d = d * _scale(widths[c], frame.image)
        times[c].append(ts)
        disps[c].append(d)
        elapsed = clock.now() - t0
        prev, fit = fit, None
        n_watch = min(len(times[i]) for i in order)
        span = max(max(t) for t in times if t) - min(min(t) for t in times if t)
        period = 1.0 / prior.freq_hz if prior is not None else math.inf
        if prior is not None and n_watch >= burst_frames:
            fit = fit_sway([(times[i], disps[i]) for i in order], prior)
            if (fit is not None and fit.samples >= 8 and fit.rms_px > 4 * max(prior.rms_px, min_rms_px)
                    and fit.amplitude_px > 4 * fit.rms_px):
                # the frames do not follow the seedling's known mode (a wrong identification, a
                # new disturbance): identify again from this view's frames
                log.info("settle: fit rms %.3f px with the prior %.2f Hz: identifying again",
                         fit.rms_px, prior.freq_hz)
                prior, fit, order = None, None, list(range(len(cams)))
                period = math.inf
            if fit is not None and span < 0.3 * period:
                # a slow swing seen over a small part of its period: offset and amplitude are
                # not told apart yet; keep sampling (a tenth of a period apart) before deciding
                fit, next_t = None, min(t0 + ts + 0.1 * period / len(order), t0 + max_wait_s)
        elif prior is None and span >= identify_span_s - 1e-9 and (frames % 4 == 0 or pending or pinned):
            # (a full fit every fourth frame: the frames come 10 ms apart, the fit is the cost)
            nyq = _nyquist_hz(times, order)
            if nyq < max_freq_hz and warning is None:
                warning = (f"settle frames at {2 * nyq:.0f} Hz per camera cannot follow a sway above {nyq:.0f} Hz "
                           f"(stiffest expected {max_freq_hz:g} Hz): it would alias; sample faster")
            fit = fit_sway([(times[i], disps[i]) for i in order], None,
                           freq_range_hz=(FREQ_RANGE_HZ[0], min(FREQ_RANGE_HZ[1], 0.9 * nyq)),
                           damping_prior=damping_prior)
            if fit is not None and span < identify_periods / fit.freq_hz:
                fit = None  # too few periods yet: frequency and damping not pinned down
            elif (fit is not None and warning is None and fit.freq_hz > 0.8 * nyq
                  and fit.amplitude_px > 3 * max(fit.rms_px, min_rms_px)):
                warning = (f"sway fitted at {fit.freq_hz:.1f} Hz, close to the {nyq:.0f} Hz Nyquist limit of "
                           f"the settle frames: it may be an alias (sample faster)")
            if fit is not None:
                period = 1.0 / fit.freq_hz
                pinned = True
        if fit is not None and not math.isfinite(fit.amplitude_px):
            fit = None
        if fit is not None:
            noise = _noise_px(fit, prior, min_rms_px, len(order))
            t_below = fit.time_below(margin * threshold_px, frame_interval_s, noise, confidence)
            if log.isEnabledFor(logging.DEBUG):
                log.debug("settle fit t=%.3f n=%d f=%.3f z=%.4f amp=%s sd=%s noise=%.4f env=%.3f bound=%.3f t_below=%.3f",
                          ts, fit.samples, fit.freq_hz, fit.damping_ratio, np.round(fit.amplitudes_px(), 3),
                          np.round(fit.amp_sd_unit, 2), noise, fit.envelope_px(ts, frame_interval_s),
                          fit.envelope_px(ts, frame_interval_s, noise, confidence), t_below)
            consistent = True
            if pending and prev is not None and c < len(prev.coefs):
                err = float(np.linalg.norm(prev.predict(order.index(c) if c in order else 0, ts)[0] - d))
                consistent = err <= 3 * max(prev_noise, min_rms_px)
            prev_noise = noise
            if t_below <= ts + 1e-9 and pending and consistent:
                residual = fit.envelope_px(ts, frame_interval_s)
                return SettleResult("predictive", True, elapsed, residual, frames, warning,
                                    [fit.envelope_px(t, frame_interval_s) for t in times[c]], fit,
                                    _dominant(fit, order), identified=prior is None)
            # the confirming frame at the predicted crossing, refitting on the way every
            # quarter period of each camera (the estimate of a slow swing improves as it is
            # watched; cameras taking turns every quarter period would each see the swing
            # every half period, at the same phase, which leaves its amplitude undetermined)
            step = 0.25 * period / len(order)
            pending = t_below <= ts + step
            next_t = t0 + min(max(t_below, ts), ts + step)
            next_t = max(next_t, clock.now())
        elif next_t < clock.now():
            pending = False
            next_t = clock.now()
        else:
            pending = False
        if should_abort is not None and should_abort():
            return SettleResult("predictive", False, elapsed, _residual(fit, elapsed, frame_interval_s), frames,
                                "aborted", [], fit)
        if elapsed >= max_wait_s or next_t - t0 > max_wait_s:
            if next_t - t0 > max_wait_s and elapsed < max_wait_s:
                clock.sleep(max(t0 + max_wait_s - clock.now(), 0.0))
                elapsed = clock.now() - t0
            residual = _residual(fit, elapsed, frame_interval_s)
            warning = (f"{warning}; " if warning else "") + (
                f"still moving after {elapsed:.2f} s (max wait {max_wait_s:g} s): fitted residual motion "
                f"{residual:.2f} px > threshold {threshold_px:g} px; captured anyway")
            log.warning("settle: %s", warning)
            return SettleResult("predictive", False, elapsed, residual, frames, warning, [], fit)


def _noise_px(fit: SwayFit, prior: SwayEstimate | None, min_rms_px: float, cams: int) -> float:
    """The tracker's noise a fit's uncertainty is taken for: the prior's (the
    identification's rms, pooled with the seedling's later views: SwayEstimate.pooled) and
    this fit's own (per degree of freedom: a burst of four frames fits itself almost
    exactly), at least `min_rms_px`."""
    own = math.sqrt(fit.rss / fit.dof) if fit.dof > 0 and math.isfinite(fit.rss) else 0.0
    ident = prior.rms_px if prior is not None and math.isfinite(prior.rms_px) else 0.0
    return max(own, ident, min_rms_px)


def _dominant(fit: SwayFit, order: list[int]) -> int | None:
    """The camera to watch next time: the one that saw the largest swing, unless another
    saw nearly as much (then None: all of them)."""
    amps = fit.amplitudes_px()
    if len(order) == 1:
        return order[0]
    ranked = sorted(amps, reverse=True)
    return order[int(np.argmax(amps))] if ranked[0] >= 1.5 * ranked[1] else None


def _residual(fit: SwayFit | None, t: float, interval_s: float) -> float:
    return fit.envelope_px(t, interval_s) if fit is not None else math.inf


def _nyquist_hz(times: list[list[float]], order: list[int]) -> float:
    """Nyquist limit of the slowest-sampled camera (half its median sample rate)."""
    rates = []
    for i in order:
        dt = np.diff(times[i])
        dt = dt[dt > 0]
        if len(dt):
            rates.append(1.0 / float(np.median(dt)))
    return 0.5 * min(rates) if rates else math.inf
