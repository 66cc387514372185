"""One view: wait out the sway, then grab every camera and write the images losslessly.

Why one object per scan: the cameras are configured once (the profile's exposure and
gain, the station's resolution) and the settle cameras are switched to a reduced
resolution only while it watches the sway (cheap frames: a real camera would use
binning or a region of interest; the simulator renders fewer rays), then back before
the capture. The cameras take turns watching the sway: a stem swinging along one
camera's line of sight is still seen by the other. Each view's metadata records what a later stage needs to trust the image:
encoder angle, settle time and residual motion, warnings, exposure. `timings` keeps
clock seconds per phase (settle, capture) and real seconds for writing, for
`station bench scan`.

Predictive mode (settle.mode: predictive) fits the swing (station.settle.wait_predictive);
its settle frames run at `settle.sample_interval_s` with the short `settle.exposure_us`
(gain making up for it). The first fit of a scan, made without a prior, identifies the
seedling's sway mode (`sway`); later views fit only amplitude and phase, and
`new_shaper()` turns the identified mode into the impulses of the profile's shaper.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Callable

from station.clock import Clock
from station.config import Profile, StationConfig
from station.hardware.protocols import Camera, CameraSettings, ConfigureReport, grab_together
from station.settle import MotionMeter, SettleResult, SwayEstimate, wait_fixed, wait_predictive, wait_settled
from station.shaping import Impulses, shaper

log = logging.getLogger("station.capture")


class Capturer:
    """Settle + capture for every view of one scan (cameras keyed by station name)."""

    def __init__(self, cameras: dict[str, Camera], station: StationConfig, profile: Profile, clock: Clock,
                 settle_cameras: list[str] | None = None, settle_width: int = 320, grab_timeout_s: float = 3.0,
                 settle_mode: str | None = None, fixed_delay_s: float | None = None) -> None:
        missing = [c.name for c in station.cameras if c.name not in cameras]
        if missing:
            raise ValueError(f"station {station.name!r}: no device for camera(s) {', '.join(missing)}")
        self.cameras = cameras
        self.station = station
        self.profile = profile
        self.clock = clock
        # every camera takes turns watching the sway (one alone is blind along its axis)
        self.settle_cameras = list(settle_cameras or [c.name for c in station.cameras])
        self.settle_width = int(settle_width)  # settle frames this wide (or the camera's width)
        self.grab_timeout_s = grab_timeout_s
        self.settle_mode = settle_mode or profile.settle.mode
        self.fixed_delay_s = profile.settle.fixed_delay_s if fixed_delay_s is None else fixed_delay_s
        self.meter = MotionMeter()
        self.reports: dict[str, ConfigureReport] = {}
        self.timings = {"settle": 0.0, "capture": 0.0, "write": 0.0}
        self._low = False
        self.reset_sway()

    def reset_sway(self) -> None:
        """A new seedling (a scan's start): identify its sway again."""
        self.sway: SwayEstimate | None = None  # the identified mode (predictive)
        self.identification: SettleResult | None = None  # the settle that identified it
        self.watch: int | None = None  # the settle camera that saw the largest swing last
        self._shaper_given = False

    def new_shaper(self) -> Impulses | None:
        """The impulses of the profile's shaper, once, right after the identification;
        None before, after, without a shaper, or when the identified step's swing is
        already below `shaper_min_motion` x threshold (shaping would only cost time)."""
        name = self.profile.scan.shaper
        if name == "none" or self.sway is None or self._shaper_given:
            return None
        self._shaper_given = True
        st = self.profile.settle
        fit = self.identification.fit if self.identification is not None else None
        if fit is not None and fit.envelope_px(fit.t_ref, st.frame_interval_s) < self.profile.scan.shaper_min_motion * st.threshold_px:
            log.info("shaping: the identified swing (%.3f px) is below %.2g x threshold: moves stay unshaped",
                     fit.envelope_px(fit.t_ref, st.frame_interval_s), self.profile.scan.shaper_min_motion)
            return None
        return shaper(name, self.sway.freq_hz, self.sway.damping_ratio)

    def _full_settings(self, name: str) -> CameraSettings:
        cc = self.station.camera(name)
        cap = self.profile.capture  # the species' exposure wins over the camera's default
        return CameraSettings(width=cc.width, height=cc.height, pixel_format=cc.pixel_format,
                              exposure_us=cap.exposure_us, gain_db=cap.gain_db, trigger=True)

    def prepare(self) -> dict[str, ConfigureReport]:
        """Configure every camera for capture; log what a device could not set."""
        for name, cam in self.cameras.items():
            rep = cam.configure(self._full_settings(name))
            self.reports[name] = rep
            for key, why in rep.unsupported.items():
                log.info("camera %s: %s not set (%s)", name, key, why)
        self._low = False
        return self.reports

    def _set_low(self, low: bool) -> None:
        if low == self._low:
            return
        predictive = self.settle_mode == "predictive"
        for name in self.settle_cameras:
            cc = self.station.camera(name)
            if cc.width <= self.settle_width and not predictive:
                continue
            s = self._full_settings(name)
            if low and cc.width > self.settle_width:
                scale = self.settle_width / cc.width
                s.width = max(16, int(round(cc.width * scale)))
                s.height = max(16, int(round(cc.height * scale)))
            if low and predictive and s.exposure_us and self.profile.settle.exposure_us < s.exposure_us:
                # short settle exposures (fast frames); the gain keeps the plant as bright
                s.gain_db = (s.gain_db or 0.0) + 20 * math.log10(s.exposure_us / self.profile.settle.exposure_us)
                s.exposure_us = self.profile.settle.exposure_us
            self.cameras[name].configure(s)
        self._low = low

    def settle(self, should_abort: Callable[[], bool] | None = None) -> SettleResult:
        """Wait out the sway per the profile (adaptive or fixed)."""
        st = self.profile.settle
        cams = [self.cameras[n] for n in self.settle_cameras]
        widths = [self.station.camera(n).width for n in self.settle_cameras]
        t0 = self.clock.now()
        self._set_low(True)
        try:
            if self.settle_mode == "fixed":
                res = wait_fixed(self.clock, self.fixed_delay_s, cams[0], st.threshold_px, widths[0],
                                 st.frame_interval_s, self.grab_timeout_s, self.meter)
            elif self.settle_mode == "predictive":
                # every camera takes turns (one is blind to a swing along its line of sight,
                # and the plant turns between views)
                res = wait_predictive(cams, self.clock, st.threshold_px, st.frame_interval_s, st.max_wait_s, widths,
                                      self.sway, None, self.grab_timeout_s, should_abort,
                                      margin=st.fit_margin, max_freq_hz=st.max_sway_hz,
                                      identify_periods=st.identify_periods,
                                      damping_prior=(st.damping_prior, st.damping_prior_sd),
                                      confidence=st.fit_confidence)
                if res.fit is not None and res.settled:
                    self.watch = res.watch
                    if not res.identified and self.sway is not None:
                        self.sway = self.sway.pooled(res.fit)  # the tracker's noise, over the views so far
                    if res.identified:  # a fit without prior (the first, or a re-identification)
                        self.sway = res.fit.estimate()
                        self.identification = res
                        self._shaper_given = False
                        log.info("sway identified: %.3f Hz, damping %.3f (amplitude %.3f px, %d frames)",
                                 self.sway.freq_hz, self.sway.damping_ratio, res.fit.amplitude_px, res.frames)
            else:
                res = wait_settled(cams, self.clock, st.threshold_px, st.consecutive_frames, st.frame_interval_s,
                                   st.max_wait_s, widths, self.grab_timeout_s, should_abort, self.meter)
        finally:
            self._set_low(False)
        self.timings["settle"] += self.clock.now() - t0
        return res

    def capture(self, folder, view: int, angle_deg: float, encoder_deg: float, settle: SettleResult,
                extra_meta: dict | None = None, skip: frozenset[str] = frozenset()) -> list:
        """Grab every camera once, all triggered together (but those in `skip`: already
        captured for this view, never overwritten), and write each image + its manifest
        line; returns the paths."""
        self._set_low(False)
        t0 = self.clock.now()
        names = [name for name in self.cameras if name not in skip]
        # triggered together: every view of the capture shows one instant, for one exposure
        frames = dict(zip(names, grab_together([self.cameras[n] for n in names], self.grab_timeout_s)))
        self.timings["capture"] += self.clock.now() - t0
        paths = []
        w0 = time.perf_counter()
        try:
            for name, frame in frames.items():
                s = self._full_settings(name)
                rep = self.reports.get(name)
                meta = {"encoder_deg": round(float(encoder_deg), 4), "frame_time": frame.timestamp,
                        "exposure_us": s.exposure_us if rep is None or "exposure_us" not in rep.unsupported else None,
                        "gain_db": s.gain_db, **settle.meta(), **(extra_meta or {})}
                meta.update({k: v for k, v in frame.meta.items() if k not in meta and _jsonable(v)})
                paths.append(folder.write_view(name, view, angle_deg, frame.image, meta))
        finally:
            self.timings["write"] += time.perf_counter() - w0
        return paths


def _jsonable(v) -> bool:
    return isinstance(v, (str, int, float, bool)) or v is None
