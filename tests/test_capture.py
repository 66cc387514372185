"""station/capture.py: configure, settle and capture every camera of a view, with
cameras that record what they were asked (the Capturer's logic, real scan folder)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from station.capture import Capturer
from station.clock import VirtualClock
from station.hardware.protocols import CameraSettings, ConfigureReport, Frame
from station.scan.folder import ScanFolder


class RecordingCamera:
    """Still frames of the configured size; keeps every configure; no exposure node."""

    def __init__(self, name: str, clock: VirtualClock) -> None:
        self.name, self.clock = name, clock
        self.configured: list[CameraSettings] = []
        self.size = (64, 46)
        self.meta = {"index": 1, "odd": object(), "exposure_us": -1}

    def open(self) -> None:
        pass

    def configure(self, settings: CameraSettings) -> ConfigureReport:
        self.configured.append(settings)
        rep = ConfigureReport()
        if settings.width and settings.height:
            self.size = (settings.width, settings.height)
            rep.applied.update(width=settings.width, height=settings.height)
        if settings.exposure_us is not None:
            rep.unsupported["exposure_us"] = "no ExposureTime node"
        return rep

    def grab(self, timeout_s: float) -> Frame:
        w, h = self.size
        self.clock.sleep(0.05)
        img = np.full((h, w, 3), 90 + len(self.name), np.uint8)
        return Frame(img, self.clock.now(), self.name, dict(self.meta))

    def close(self) -> None:
        pass


@pytest.fixture
def parts(tmp_path, small_station_profile):
    station, profile = small_station_profile(128, 92, fixed_delay_s=0.3)
    clock = VirtualClock()
    cams = {c.name: RecordingCamera(c.name, clock) for c in station.cameras}
    folder = ScanFolder.create(tmp_path, "P-1", profile, station, {"cameras": {}, "warnings": []},
                               started_at=time.time(), views=2, cameras=list(cams))
    return station, profile, clock, cams, folder


def test_every_station_camera_needs_a_device(parts):
    station, profile, clock, cams, _ = parts
    cams.pop("oblique")
    with pytest.raises(ValueError, match="no device for camera.*oblique"):
        Capturer(cams, station, profile, clock)


def test_prepare_configures_the_station_size_and_the_species_exposure(parts):
    station, profile, clock, cams, _ = parts
    cap = Capturer(cams, station, profile, clock, settle_width=64)
    reports = cap.prepare()
    for name, cam in cams.items():
        s = cam.configured[-1]
        assert (s.width, s.height) == (128, 92) and s.exposure_us == profile.capture.exposure_us and s.trigger
        assert "exposure_us" in reports[name].unsupported


def test_settle_frames_are_small_and_the_capture_full_size(parts):
    station, profile, clock, cams, folder = parts
    cap = Capturer(cams, station, profile, clock, settle_width=64)
    cap.prepare()
    t0 = clock.now()
    res = cap.settle()
    assert clock.now() - t0 >= profile.settle.fixed_delay_s
    assert any(s.width == 64 for s in cams["front"].configured)  # settle frames at settle_width
    assert (cams["front"].configured[-1].width, cams["front"].configured[-1].height) == (128, 92)
    paths = cap.capture(folder, 0, 0.0, 0.01, res)
    assert len(paths) == 2
    recs = folder.manifest()
    assert {r["camera"] for r in recs} == {"front", "oblique"}
    for r in recs:
        assert (r["width"], r["height"]) == (128, 92) and r["encoder_deg"] == 0.01
        assert r["exposure_us"] is None  # the device could not set it: not claimed
        assert r["index"] == 1 and "odd" not in r  # frame metadata: JSON-able only, never overriding


def test_capture_skips_the_cameras_already_captured(parts):
    station, profile, clock, cams, folder = parts
    cap = Capturer(cams, station, profile, clock, settle_width=64)
    cap.prepare()
    res = cap.settle()
    assert len(cap.capture(folder, 1, 5.0, 5.0, res, skip=frozenset({"front"}))) == 1
    assert [r["camera"] for r in folder.manifest()] == ["oblique"]
    assert cap.timings["settle"] > 0 and cap.timings["capture"] > 0


class TriggerableCamera(RecordingCamera):
    """A RecordingCamera whose exposure can be triggered apart from its fetch."""

    def __init__(self, name: str, clock: VirtualClock) -> None:
        super().__init__(name, clock)
        self.pending = None

    def trigger_exposure(self) -> None:
        self.pending = self.clock.now()

    def collect(self, timeout_s: float) -> Frame:
        t, self.pending = self.pending, None
        if t is None:
            return self.grab(timeout_s)
        self.clock.sleep(max(t + 0.05 - self.clock.now(), 0.0))
        w, h = self.size
        return Frame(np.full((h, w, 3), 90, np.uint8), t, self.name, {})


@pytest.mark.parametrize("kind, cost", [(TriggerableCamera, 0.05), (RecordingCamera, 0.10)])
def test_the_cameras_of_a_capture_are_triggered_together(tmp_path, small_station_profile, kind, cost):
    """Cameras that can be triggered apart expose at one instant: the capture costs one
    frame period and the views carry one frame time; others are grabbed in turn."""
    station, profile = small_station_profile(128, 92, fixed_delay_s=0.3)
    clock = VirtualClock()
    cams = {c.name: kind(c.name, clock) for c in station.cameras}
    assert len(cams) == 2
    folder = ScanFolder.create(tmp_path, "P-1", profile, station, {"cameras": {}, "warnings": []},
                               started_at=time.time(), views=1, cameras=list(cams))
    cap = Capturer(cams, station, profile, clock, settle_width=64)
    cap.prepare()
    res = cap.settle()
    cap.capture(folder, 0, 0.0, 0.0, res)
    assert cap.timings["capture"] == pytest.approx(cost)
    times = {r["camera"]: r["frame_time"] for r in folder.manifest()}
    assert (len(set(times.values())) == 1) == (kind is TriggerableCamera)
