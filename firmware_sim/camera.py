"""A simulated GenICam-like camera that photographs the synthetic station world.

Why it behaves like a real one: the daemon and the calibration code talk to it only
through `station.hardware.protocols.Camera`. It has a native sensor (the intrinsics it
is built with) that binning/ROI-like `width`/`height` rescale, an exposure that sets the
brightness and integrates motion (a frame grabbed while the table turns or the
seedling sways shows blur/ghosts: the world is rendered at a few instants across the
exposure and averaged), gain in dB, seeded sensor noise (same seed, same frames), and
a frame period that advances the shared clock. Settings it cannot honour come back in
`ConfigureReport.unsupported`, as a real GenICam node would refuse them.

Test-only hooks carry a `sim_` prefix: `sim_fail_next` (timeouts), `sim_unplug` /
`sim_replug` (a lost device), `sim_last_result` (the ground-truth maps of the last frame).
"""

from __future__ import annotations

import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from firmware_sim.exposure_worker import ExposureWorker, ExposureWorkerError
from firmware_sim.render import Renderer, RenderResult, draw_noise, render_exposure, sensor_image
from firmware_sim.world.scene import PLATTER_RADIUS_MM, StationWorld
from station.camera_model import CameraModel, Intrinsics, Pose
from station.clock import Clock
from station.hardware.protocols import (CameraError, CameraLost, CameraSettings, CameraTimeout,
                                        ConfigureReport, Frame)

PIXEL_FORMATS = ("RGB8", "RGB8Packed")
EXPOSURE_RANGE_US = (20.0, 1_000_000.0)
GAIN_RANGE_DB = (0.0, 24.0)
MIN_SIZE = 16
# a triggered exposure larger than this renders here: its maps (~230 MB at 3840 x 2748) cost
# more to send back than rendering side by side saves (bench render: 0.91 x at 4K)
_WORKER_MAX_PIXELS = 1_500_000
_AHEAD_MISSES_MAX = 4  # frames rendered ahead for nothing (net of those used) before it stops


_NOISE_POOL: ThreadPoolExecutor | None = None
_NOISE_LOCK = threading.Lock()


def _forget_noise_pool() -> None:
    global _NOISE_POOL, _NOISE_LOCK
    _NOISE_POOL, _NOISE_LOCK = None, threading.Lock()  # a forked child has no pool thread


os.register_at_fork(after_in_child=_forget_noise_pool)


def _noise_pool() -> ThreadPoolExecutor:
    """One thread that draws a frame's read noise while the frame renders (same stream)."""
    global _NOISE_POOL
    with _NOISE_LOCK:
        if _NOISE_POOL is None:
            _NOISE_POOL = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sim-noise")
        return _NOISE_POOL


def _same_exposure(cam_a: CameraModel, scenes_a, cam_b: CameraModel, scenes_b) -> bool:
    """Whether two exposures render the same: the same camera, and at every instant the same
    parts at the same vertices under the same lights."""
    return (cam_a.intrinsics == cam_b.intrinsics and np.array_equal(cam_a.pose.R, cam_b.pose.R)
            and np.array_equal(cam_a.pose.t, cam_b.pose.t) and len(scenes_a) == len(scenes_b)
            and all(la == lb and oa == ob and len(pa) == len(pb)
                    and all(p.part is q.part and np.array_equal(p.vertices_world, q.vertices_world)
                            for p, q in zip(pa, pb))
                    for (pa, la, oa), (pb, lb, ob) in zip(scenes_a, scenes_b)))


class SimCamera:
    """`Camera` protocol over `StationWorld`; `pose` is world -> camera (OpenCV frame)."""

    def __init__(self, name: str, world: StationWorld, intrinsics: Intrinsics, pose: Pose,
                 clock: Clock, exposure_us: float = 20_000.0, frame_interval_s: float = 0.1,
                 noise_sigma: float = 1.0, seed: int = 0, gain_db: float = 0.0,
                 ref_exposure_us: float = 20_000.0, sub_instants: int = 3,
                 parallel_exposures: bool = False) -> None:
        if sub_instants < 1:
            raise ValueError(f"camera {name}: sub_instants must be >= 1, got {sub_instants}")
        if frame_interval_s <= 0:
            raise ValueError(f"camera {name}: frame_interval_s must be > 0, got {frame_interval_s}")
        self.name = name
        self.world = world
        self.native = intrinsics
        self.intrinsics = intrinsics
        self.pose = pose
        self.clock = clock
        self.exposure_us = float(exposure_us)
        self.gain_db = float(gain_db)
        self.frame_interval_s = float(frame_interval_s)
        self.noise_sigma = float(noise_sigma)
        self.seed = int(seed)
        self.ref_exposure_us = float(ref_exposure_us)
        self.sub_instants = int(sub_instants)
        self.trigger = True
        self.pixel_format = "RGB8"
        self._open = False
        self._present = True
        self._fail_next = 0
        self._index = 0
        self._pending: float | None = None  # the instant of a trigger not yet collected
        self.sim_last_result: RenderResult | None = None
        # triggered exposures and settle frames ahead rendered by a process of this camera's
        # own (exposure_worker.py): the cameras of a capture render side by side
        self.parallel_exposures = bool(parallel_exposures)
        self._worker = None
        self._submitted = None  # (instant, camera, scenes) of the exposure the worker renders
        self._ahead_misses = 0  # settle frames rendered ahead that no grab wanted (net of hits)
        self.sim_worker_frames = 0  # frames the worker rendered (a test's view of it)

    @property
    def camera_model(self) -> CameraModel:
        """The true camera (intrinsics at the current resolution, pose): ground truth."""
        return CameraModel(self.intrinsics, self.pose)

    # --- protocol ---------------------------------------------------------------------

    def open(self) -> None:
        if not self._present:
            raise CameraLost(f"camera {self.name}: device not found (unplugged?)")
        self._open = True
        if self.parallel_exposures and self._worker is None:
            self._worker = ExposureWorker(self.world.renderer.settings, self.name)  # starts meanwhile

    def close(self) -> None:
        self._open = False
        self._drain()
        if self._worker is not None:
            self._worker.close()
            self._worker = None

    def configure(self, settings: CameraSettings) -> ConfigureReport:
        self._require_open()
        rep = ConfigureReport()
        if settings.width is not None or settings.height is not None:
            w = int(settings.width if settings.width is not None else self.intrinsics.width)
            h = int(settings.height if settings.height is not None else self.intrinsics.height)
            nw, nh = self.native.width, self.native.height
            if not (MIN_SIZE <= w <= nw and MIN_SIZE <= h <= nh):
                why = f"{w}x{h} outside the sensor's {MIN_SIZE}x{MIN_SIZE}..{nw}x{nh}"
                if settings.width is not None:
                    rep.unsupported["width"] = why
                if settings.height is not None:
                    rep.unsupported["height"] = why
            else:
                self.intrinsics = self.native.scaled(w, h)
                if settings.width is not None:
                    rep.applied["width"] = w
                if settings.height is not None:
                    rep.applied["height"] = h
        if settings.pixel_format is not None:
            if settings.pixel_format in PIXEL_FORMATS:
                self.pixel_format = settings.pixel_format
                rep.applied["pixel_format"] = settings.pixel_format
            else:
                rep.unsupported["pixel_format"] = (f"{settings.pixel_format!r} not offered "
                                                   f"(PixelFormat: {', '.join(PIXEL_FORMATS)})")
        if settings.exposure_us is not None:
            e = float(settings.exposure_us)
            lo, hi = EXPOSURE_RANGE_US
            if math.isfinite(e) and lo <= e <= hi:
                self.exposure_us = e
                rep.applied["exposure_us"] = e
            else:
                rep.unsupported["exposure_us"] = f"{settings.exposure_us} outside ExposureTime {lo}..{hi} us"
        if settings.gain_db is not None:
            g = float(settings.gain_db)
            lo, hi = GAIN_RANGE_DB
            if math.isfinite(g) and lo <= g <= hi:
                self.gain_db = g
                rep.applied["gain_db"] = g
            else:
                rep.unsupported["gain_db"] = f"{settings.gain_db} outside Gain {lo}..{hi} dB"
        if settings.trigger is not None:
            self.trigger = bool(settings.trigger)
            rep.applied["trigger"] = self.trigger
        return rep

    def grab(self, timeout_s: float) -> Frame:
        self._require_open()
        t0 = self.clock.now()
        if self.parallel_exposures:
            self._render_ahead(t0)
        return self._frame(t0, timeout_s, triggered=False)

    def _render_ahead(self, t0: float) -> None:
        """Let the worker render the frame one period after this one while this one renders
        here. The settle loop grabs its frames in back-to-back pairs (station/settle.py), so
        the second of a pair comes exactly then; a frame that was itself rendered ahead
        starts nothing (the next grab follows a gap). A camera whose frames ahead keep
        going unused stops rendering ahead (`_ahead_misses`)."""
        sub = self._submitted
        if sub is not None and sub[0] == t0:
            return  # this frame is being rendered ahead: the next one comes after a gap
        if self._ahead_misses > _AHEAD_MISSES_MAX:
            return
        self._submit(t0 + max(self.frame_interval_s, self.exposure_us * 1e-6))

    def trigger_exposure(self) -> None:
        """Start an exposure at the clock's now; `collect` renders and delivers it (with
        `parallel_exposures`, its own process starts rendering it now, up to 1.5 Mpx)."""
        self._require_open()
        self._pending = self.clock.now()
        if self.intrinsics.width * self.intrinsics.height <= _WORKER_MAX_PIXELS:
            self._submit(self._pending)

    def collect(self, timeout_s: float) -> Frame:
        """The frame exposed from the last trigger; the clock runs on to one frame period
        after the trigger (a second camera triggered with this one costs nothing more)."""
        self._require_open()
        t0, self._pending = self._pending, None
        if t0 is None:
            return self.grab(timeout_s)
        return self._frame(t0, timeout_s, triggered=True)

    def _frame(self, t0: float, timeout_s: float, triggered: bool) -> Frame:
        exposure_s = self.exposure_us * 1e-6
        if self._fail_next > 0:
            self._fail_next -= 1
            self.clock.sleep(timeout_s)
            raise CameraTimeout(f"camera {self.name}: no frame within {timeout_s} s")
        if exposure_s > timeout_s:
            self.clock.sleep(timeout_s)
            raise CameraTimeout(f"camera {self.name}: exposure {exposure_s:.3f} s exceeds the "
                                f"grab timeout {timeout_s} s")
        self.sim_last_result = None  # let the previous frame's maps go before rendering
        noise = None
        if self.noise_sigma > 0:  # frame k's noise stream, drawn while the frame renders
            rng = np.random.default_rng([self.seed, self._index])
            noise = _noise_pool().submit(draw_noise, rng, self.intrinsics.width * self.intrinsics.height * 3)
        radiance, result, instants = self._integrate(t0, exposure_s)
        gain = self.exposure_us / self.ref_exposure_us * 10.0 ** (self.gain_db / 20.0)
        image = sensor_image(radiance, gain, self.noise_sigma, None, noise.result() if noise is not None else None)
        angle, sway = self.world.state_at(t0 + exposure_s / 2)
        meta = {"index": self._index, "exposure_us": self.exposure_us, "gain_db": self.gain_db,
                "width": self.intrinsics.width, "height": self.intrinsics.height,
                # simulator truth: sim_ keys (they reach the manifest; a real camera has none)
                "sim_turntable_deg": angle, "sim_sway_mm": [float(x) for x in sway],
                "sim_sub_instants": instants}
        self._index += 1
        self.sim_last_result = result
        period = max(self.frame_interval_s, exposure_s)
        if triggered:  # the period runs from the trigger (rendering takes no camera time)
            self.clock.sleep(max(t0 + period - self.clock.now(), 0.0))
        else:
            self.clock.sleep(period)
        return Frame(image=image, timestamp=t0, camera=self.name, meta=meta)

    # --- simulation -------------------------------------------------------------------

    def _instants(self, t0: float, exposure_s: float) -> list[tuple]:
        """The world's scene (posed parts, lights, their state) at each instant rendered for
        an exposure from t0: one if nothing moves, else `sub_instants` across it."""
        n = self.sub_instants
        times = [t0 + (k + 0.5) / n * exposure_s for k in range(n)]
        states = [self.world.state_at(t) for t in times]
        a0, s0 = states[0]
        cam = self.camera_model
        # "still" = nothing moves by more than ~0.05 px across the exposure (a decaying
        # sway would otherwise cost three renders per frame for half a minute)
        tol_mm = 0.05 * float(np.linalg.norm(cam.pose.center)) / min(cam.intrinsics.fx, cam.intrinsics.fy)
        reach = PLATTER_RADIUS_MM
        still = all(abs(np.deg2rad(a - a0)) * reach < tol_mm and np.allclose(s, s0, rtol=0.0, atol=tol_mm)
                    for a, s in states[1:])
        return [self.world.scene_at(times[n // 2])] if still else [self.world.scene_at(t) for t in times]

    def _worker_ready(self):
        """The worker, when it renders what this camera would: the world's own renderer kind
        and settings (a test may swap in the reference renderer)."""
        w = self._worker
        r = self.world.renderer
        if w is None or w.broken or type(r) is not Renderer or r.settings != w.settings:
            return None
        return w

    def _submit(self, t0: float) -> None:
        self._drain()
        w = self._worker_ready()
        if w is None:
            return
        cam, scenes = self.camera_model, self._instants(t0, self.exposure_us * 1e-6)
        try:
            w.submit(cam, scenes)
        except ExposureWorkerError:
            return
        self._submitted = (t0, cam, scenes)

    def _drain(self) -> None:
        """Take back (and drop) an exposure the worker renders that nobody will collect."""
        if self._submitted is not None:
            self._submitted = None
            self._ahead_misses += 1
            try:
                self._worker.result()
            except Exception:  # the frame is not wanted: neither is its error
                pass

    def _submitted_result(self, t0: float, cam: CameraModel, scenes: list[tuple]):
        """The worker's render of the exposure at t0, if it is rendering exactly it, else
        None (one it renders for a later instant is left to that frame's grab)."""
        sub = self._submitted
        if sub is None or sub[0] > t0:
            return None
        if sub[0] < t0 or not _same_exposure(sub[1], sub[2], cam, scenes) or self._worker_ready() is None:
            self._drain()  # an instant gone by, or the world changed since: nobody will collect it
            return None
        self._submitted = None
        try:
            got = self._worker.result()
        except ExposureWorkerError:
            return None
        self.sim_worker_frames += 1
        self._ahead_misses = max(self._ahead_misses - 1, -_AHEAD_MISSES_MAX)
        return got

    def _integrate(self, t0: float, exposure_s: float) -> tuple[np.ndarray, RenderResult, int]:
        """Average the world's radiance over the exposure; one render if nothing moves."""
        cam = self.camera_model
        scenes = self._instants(t0, exposure_s)
        got = self._submitted_result(t0, cam, scenes)
        return got if got is not None else render_exposure(self.world.renderer, cam, scenes)

    def _require_open(self) -> None:
        if not self._present:
            raise CameraLost(f"camera {self.name}: device disappeared (unplugged?)")
        if not self._open:
            raise CameraError(f"camera {self.name}: not open")

    def sim_fail_next(self, n: int = 1) -> None:
        """The next n grabs time out (a dropped trigger / lost packets)."""
        self._fail_next = int(n)

    def sim_unplug(self) -> None:
        self._present = False
        self._open = False

    def sim_replug(self) -> None:
        self._present = True
