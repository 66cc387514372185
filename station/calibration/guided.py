"""The guided capture: grab, detect, keep or reject, show coverage, until enough.

The same loop serves a person at the box (the `ConsoleTechnician`: Enter for the next
pose, the coverage map on the terminal and the front panel) and the simulator (the
`SimTechnician`, which moves the board itself), so the simulated run tests the real logic.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from station.calibration.corners import CoverageTracker, Detection, find_board

log = logging.getLogger(__name__)


class Technician(Protocol):
    def next_pose(self, hint: str = "") -> bool:
        """Move the board to a new pose (hint: what is still missing); False = stop."""

    def capture(self, camera, timeout_s: float):
        """Take the frame for this pose (normally `camera.grab`)."""


class ConsoleTechnician:
    """A person: prompts on the terminal (and the panel), waits for Enter; 'q' stops."""

    def __init__(self, prompt: Callable[[str], str] = input, panel=None) -> None:
        self.prompt, self.panel = prompt, panel

    def next_pose(self, hint: str = "") -> bool:
        if self.panel is not None:
            self.panel.show(["MOVE BOARD", hint[:20], "then press OK"])
        ans = self.prompt(f"move the board ({hint or 'new pose'}) and press Enter, q to stop: ")
        return ans.strip().lower() != "q"

    def capture(self, camera, timeout_s: float):
        return camera.grab(timeout_s)


@dataclass
class CaptureLog:
    kept: list[Detection] = field(default_factory=list)
    frames: int = 0
    images: dict[str, np.ndarray] = field(default_factory=dict)  # first kept frames, for the report
    lines: list[str] = field(default_factory=list)


def guided_capture(camera, technician: Technician, tracker: CoverageTracker, pattern: tuple[int, int],
                   max_frames: int = 80, grab_timeout_s: float = 2.0,
                   show: Callable[[str], None] | None = None, panel=None, camera_name: str = "",
                   first_pose_ready: bool = False) -> CaptureLog:
    """Run the capture until the tracker is satisfied or `max_frames` were taken
    (`first_pose_ready`: the board is already at its first pose)."""
    out = CaptureLog()
    ready = first_pose_ready
    while not tracker.sufficient() and out.frames < max_frames:
        miss = tracker.missing()
        if not ready and not technician.next_pose(miss[0] if miss else ""):
            break
        ready = False
        frame = technician.capture(camera, grab_timeout_s)
        src = f"{camera_name or 'cam'}-{out.frames:03d}"
        out.frames += 1
        det, why = find_board(frame.image, pattern, source=src)
        v = tracker.offer(det, source=src)
        reason = v.reason if det is not None else why
        if det is None:
            tracker.rejected[-1] = (src, why)
        elif v.accepted and len(out.images) < 3:
            out.images[src] = frame.image  # a few kept frames for the report picture
        line = f"{src}: {'kept' if v.accepted else 'rejected'}: {reason}"
        out.lines.append(line)
        log.info(line)
        if show is not None:
            show(line + "\n" + tracker.text())
        if panel is not None:
            panel.show(tracker.panel_lines(getattr(panel, "width", 20), getattr(panel, "lines", 4)))
    out.kept = list(tracker.accepted)
    return out


def auto_expose(camera, grab_timeout_s: float = 2.0, start_us: float | None = None,
                low: float = 120.0, high: float = 235.0, tries: int = 6) -> float | None:
    """Set the exposure so that the brightest 0.1 % of the image sits between `low` and
    `high` DN: saturated edges move silhouettes and corners, dark ones add noise. Returns
    the exposure used (None if the camera does not take an exposure)."""
    from station.hardware.protocols import CameraSettings

    us = start_us if start_us is not None else float(getattr(camera, "exposure_us", 20_000.0))
    for _ in range(tries):
        rep = camera.configure(CameraSettings(exposure_us=us))
        if "exposure_us" in rep.unsupported:
            return None
        img = camera.grab(grab_timeout_s).image
        top = float(np.percentile(img, 99.9))
        if low <= top <= high:
            return us
        us = us * (0.5 if top >= 254.5 else float(np.clip(0.5 * (low + high) / max(top, 1.0), 0.25, 4.0)))
    return us
