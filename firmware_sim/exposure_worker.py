"""A helper process that renders one simulated camera's triggered exposures.

Why: a capture triggers every camera at once and then collects their frames one after
the other, so in one process the two 1280 x 916 renders of a view (three each while the
seedling still sways by a hair) run in a row: half of a demo scan's wall time. Render
threads side by side in one process contend for the GIL instead of overlapping (docs/
simulated-camera.md), so each camera gets its own process: `submit` hands it the
exposure's posed parts at each sub-instant when the camera is triggered, and `result`
takes the averaged radiance back when the frame is collected. The frames are the ones
the camera would render itself, bit for bit: the same renderer code and settings on the
same vertices, and the sensor noise is still added by the camera, in its own order.

The parts travel once: the worker keeps those it was sent under a key the camera holds
(an LRU of `_KEEP` parts, so a long-lived camera over many worlds stays bounded), and a
request names the rest by key. A part that cannot be pickled (a test's ad-hoc albedo),
a worker that died, or any transport error makes the camera render that exposure itself
(`ExposureWorkerError`), so the worst case is the speed of before.
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing
import pickle
from collections import OrderedDict
from typing import Sequence

import numpy as np

from firmware_sim.render import Light, Posed, RenderResult, RenderSettings

log = logging.getLogger(__name__)

_KEEP = 64  # parts kept per worker (a seedling is 4-12 parts; the scene adds 2-3)
_START_TIMEOUT_S = 120.0  # importing numpy, open3d and numba's cached kernels on a busy machine


class ExposureWorkerError(RuntimeError):
    """The worker cannot render this exposure: the camera renders it itself."""


def _serve(conn, settings: RenderSettings) -> None:
    """The worker's loop: ("render", camera, [([(key, vertices), ...], lights, light_on)
    per instant], {key: part} new, [keys] to forget) -> ("ok", radiance, mid result, n)."""
    from firmware_sim.render import Renderer, render_exposure

    renderer = Renderer(settings)
    parts: dict[int, object] = {}
    conn.send(("ready",))
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        if msg[0] == "stop":
            return
        _, camera, instants, new_parts, forget = msg
        for k in forget:
            parts.pop(k, None)
        parts.update(new_parts)
        try:
            scenes = [([Posed(parts[key], v) for key, v in keyed], lights, on) for keyed, lights, on in instants]
            # one pickle: a radiance that is mid's own goes once
            conn.send(("ok", *render_exposure(renderer, camera, scenes)))
        except Exception as e:  # the camera raises it as its own render would have
            conn.send(("error", e))


class ExposureWorker:
    """One camera's render process (spawned at construction, ready in the background)."""

    def __init__(self, settings: RenderSettings, name: str = "camera") -> None:
        ctx = multiprocessing.get_context("spawn")  # no fork of a process with threads
        self.name = name
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, settings), daemon=True,
                                 name=f"sim-exposure-{name}")
        self._proc.start()
        child.close()
        self._ready = False
        self._parts: OrderedDict[int, object] = OrderedDict()  # key (id) -> part, held so ids stay unique
        self._forget: list[int] = []
        self._busy = False
        self.broken = False
        self.settings = dataclasses.replace(settings)  # a copy: settings changed later in place no longer match

    def _wait_ready(self) -> None:
        if self._ready:
            return
        if not self._conn.poll(_START_TIMEOUT_S):
            raise ExposureWorkerError(f"camera {self.name}: its render process did not start")
        if self._conn.recv() != ("ready",):
            raise ExposureWorkerError(f"camera {self.name}: its render process sent no ready")
        self._ready = True

    def submit(self, camera, scenes: Sequence[tuple[Sequence[Posed], Sequence[Light], dict[int, bool]]]) -> None:
        """Start rendering an exposure: its scene (posed parts, lights, light_on) at each
        sub-instant, averaged as `render_exposure` does."""
        if self.broken:
            raise ExposureWorkerError(f"camera {self.name}: its render process failed earlier")
        if self._busy:
            raise ExposureWorkerError(f"camera {self.name}: an exposure is still being rendered")
        new: dict[int, object] = {}
        instants = []
        for posed, lights, on in scenes:
            keyed = []
            for p in posed:
                key = id(p.part)
                if key in self._parts and self._parts[key] is p.part:
                    self._parts.move_to_end(key)
                elif key not in new:
                    new[key] = p.part
                keyed.append((key, p.vertices_world))
            instants.append((keyed, tuple(lights), dict(on or {})))
        try:
            self._wait_ready()
            # Connection.send pickles the whole message before it writes a byte: a part that
            # cannot be pickled leaves the pipe as it was
            self._conn.send(("render", camera, instants, new, self._forget))
        except (pickle.PicklingError, AttributeError, TypeError) as e:
            raise ExposureWorkerError(f"camera {self.name}: a part cannot go to the render process ({e})") from None
        except (OSError, EOFError, ExposureWorkerError) as e:
            self._fail(e)
        self._forget = []
        for key, part in new.items():
            self._parts[key] = part
        while len(self._parts) > _KEEP:
            key, _ = self._parts.popitem(last=False)
            self._forget.append(key)
        self._busy = True

    def result(self) -> tuple[np.ndarray, RenderResult, int]:
        """(radiance averaged over the sub-instants, the middle one's result, their count)."""
        if not self._busy:
            raise ExposureWorkerError(f"camera {self.name}: no exposure was submitted")
        self._busy = False
        try:
            msg = self._conn.recv()
        except (OSError, EOFError) as e:
            self._fail(e)
        if msg[0] == "error":
            raise msg[1]
        _, radiance, mid, n = msg
        return radiance, mid, n

    def _fail(self, e: Exception):
        self.broken = True
        self._busy = False
        log.warning("camera %s: render process lost (%s); rendering in the camera's own process", self.name, e)
        self.close()
        raise ExposureWorkerError(f"camera {self.name}: render process lost ({e})") from None

    def close(self) -> None:
        try:
            if self._proc.is_alive():
                try:
                    self._conn.send(("stop",))
                except (OSError, EOFError):
                    pass
                self._proc.join(timeout=5.0)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join(timeout=5.0)
        finally:
            self._conn.close()
