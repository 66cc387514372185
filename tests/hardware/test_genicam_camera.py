"""GenICamCamera against the real GenTL stack of viky.cti (three simulated devices).

Loss is injected the way a vanished device shows up in GenTL: the device handle under
the driver's acquirer is closed, so the producer answers the next fetch with
InvalidHandle -- exactly what the driver sees when a camera is unplugged.
"""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from station.clock import VirtualClock
from station.hardware.genicam_camera import GenICamCamera, genicam_producer_path, hold_producer, list_devices
from station.hardware.pixel_formats import SUPPORTED, UnsupportedPixelFormat, to_rgb8
from station.hardware.protocols import (
    Camera, CameraError, CameraLost, CameraSettings, CameraTimeout,
)

CTI = genicam_producer_path()


@pytest.fixture(scope="module")
def keepalive():
    """Holds the shared Harvester open for the whole module (loading it once)."""
    with hold_producer(CTI):
        yield


def _camera(selector, **kw) -> GenICamCamera:
    cam = GenICamCamera(f"cam-{selector}", CTI, selector, VirtualClock(), **kw)
    cam.open()
    return cam


@pytest.mark.parametrize("selector, serial", [
    (0, "0"), ("1", "1"), ("VikyTL_DEV_blue", "2"), ({"serial_number": "0"}, "0"),
])
def test_open_by_selector_and_grab(keepalive, selector, serial):
    cam = _camera(selector)
    try:
        assert isinstance(cam, Camera)
        assert cam.device_info["serial_number"] == serial
        report = cam.configure(CameraSettings(pixel_format="RGBa8", width=400, height=400,
                                              exposure_us=5000, gain_db=3.0, trigger=True))
        assert report.applied == {"pixel_format": "RGBa8", "width": 400, "height": 400}
        assert set(report.unsupported) == {"exposure_us", "gain_db", "trigger"}
        assert "ExposureTime" in report.unsupported["exposure_us"]
        frame = cam.grab(timeout_s=3.0)
        assert frame.image.shape == (400, 400, 3) and frame.image.dtype == np.uint8
        assert frame.image.std() > 1.0, "viky draws a moving ball; a flat frame is wrong"
        assert frame.camera == cam.name and frame.meta["pixel_format"] == "RGBa8"
        assert frame.timestamp == cam.clock.now()
    finally:
        cam.close()


def test_ambiguous_or_missing_selector_is_a_clear_error(keepalive):
    for sel, words in (("Viky", "several devices"), ("nope", "no device matches"),
                       (7, "no device at index 7")):
        cam = GenICamCamera("x", CTI, sel, VirtualClock())
        with pytest.raises(CameraError, match=words) as info:
            cam.open()
        assert "serial_number=0" in str(info.value)  # lists what is there
    with pytest.raises(CameraError, match="does not exist"):
        GenICamCamera("x", "/nonexistent/p.cti", 0, VirtualClock()).open()


def test_geometry_mono_and_out_of_range(keepalive):
    cam = _camera("0")
    try:
        report = cam.configure(CameraSettings(pixel_format="Mono8", width=320, height=240))
        assert report.applied == {"pixel_format": "Mono8", "width": 320, "height": 240}
        img = cam.grab(3.0).image
        assert img.shape == (240, 320, 3)
        assert np.array_equal(img[..., 0], img[..., 1]) and img.std() > 1.0
        bad = cam.configure(CameraSettings(width=5000, pixel_format="YUV422_8"))
        assert "out of range" in bad.unsupported["width"]
        assert "PixelFormat" in bad.unsupported["pixel_format"]
        # what the device kept is still used:
        assert cam.grab(3.0).image.shape == (240, 320, 3)
    finally:
        cam.close()


def test_two_cameras_at_once_give_distinct_streams(keepalive):
    front, oblique = _camera("0"), _camera("1")
    try:
        for cam in (front, oblique):
            cam.configure(CameraSettings(pixel_format="RGBa8"))
        frames = [(front.grab(3.0), oblique.grab(3.0)) for _ in range(3)]
        for f, o in frames:
            assert f.camera != o.camera and f.image.shape == o.image.shape == (400, 400, 3)
        # viky colours each device differently (red / green devices)
        f_mean = frames[-1][0].image.reshape(-1, 3).mean(axis=0)
        o_mean = frames[-1][1].image.reshape(-1, 3).mean(axis=0)
        assert not np.allclose(f_mean, o_mean, atol=0.5)
    finally:
        front.close()
        oblique.close()


def test_two_cameras_triggered_together_each_give_their_own_frame(keepalive):
    """grab_together over two devices: both triggered, then both fetched, each its own
    stream, stamped at its trigger; a lost device in between is reopened by collect."""
    from station.hardware.protocols import grab_together

    front, oblique = _camera("0"), _camera("1")
    try:
        for cam in (front, oblique):
            cam.configure(CameraSettings(pixel_format="RGBa8", trigger=True))
        for _ in range(3):
            f, o = grab_together([front, oblique], 3.0)
            assert (f.camera, o.camera) == (front.name, oblique.name)
            assert f.image.shape == o.image.shape == (400, 400, 3)
        assert not np.allclose(f.image.reshape(-1, 3).mean(0), o.image.reshape(-1, 3).mean(0), atol=0.5)
        front.trigger_exposure()
        front.acquirer.destroy()  # the device goes between the trigger and the fetch
        frame = front.collect(3.0)
        assert frame.image.shape == (400, 400, 3) and frame.meta.get("reopened_after_attempts") == 1
    finally:
        front.close()
        oblique.close()


def test_frames_are_copies_not_views_of_requeued_buffers(keepalive):
    cam = _camera("0")
    try:
        cam.configure(CameraSettings(pixel_format="RGBa8"))
        first = cam.grab(3.0).image
        snapshot = first.copy()
        for _ in range(4):
            cam.grab(3.0)
        assert first.flags.owndata or first.base is None or first.base.flags.owndata
        assert np.array_equal(first, snapshot), "buffer reuse changed an earlier frame"
    finally:
        cam.close()


def test_fetch_timeout_raises_camera_timeout(keepalive):
    cam = _camera("1", extra_nodes={"AcquisitionFrameRate": 1.0}, timeouts_before_reopen=2)
    try:
        report = cam.configure(CameraSettings(pixel_format="RGBa8"))
        assert report.applied["AcquisitionFrameRate"] == 1.0
        cam.grab(3.0)  # a frame every second: the next is ~1 s away
        t0 = time.monotonic()
        with pytest.raises(CameraTimeout, match="no frame within 0.2"):
            cam.grab(0.2)
        assert time.monotonic() - t0 < 0.8
        assert cam.grab(3.0).image.shape == (400, 400, 3)  # still usable afterwards
        assert cam.reopen_count == 0
        for _ in range(2):  # a camera that stays silent is reopened on the next grab
            with pytest.raises(CameraTimeout):
                cam.grab(0.05)
        frame = cam.grab(3.0)
        assert cam.reopen_count == 1 and frame.meta["reopened_after_attempts"] == 1
        nm = cam.acquirer.remote_device.node_map
        assert nm.AcquisitionFrameRate.value == 1.0  # re-applied on the new acquirer
        # the same through trigger_exposure / collect (grab_together's path)
        for _ in range(2):
            cam.trigger_exposure()
            with pytest.raises(CameraTimeout):
                cam.collect(0.05)
        cam.trigger_exposure()
        frame = cam.collect(3.0)
        assert cam.reopen_count == 2 and frame.meta["reopened_after_attempts"] == 1
    finally:
        cam.close()


def test_lost_device_is_reopened_and_settings_reapplied(keepalive):
    cam = _camera("0")
    try:
        cam.configure(CameraSettings(pixel_format="Mono8", width=256, height=200))
        cam.grab(3.0)
        old = cam.acquirer
        old.device.close()  # the device handle vanishes under the driver
        frame = cam.grab(3.0)
        assert cam.acquirer is not old and cam.reopen_count == 1
        assert frame.meta["reopened_after_attempts"] == 1
        assert frame.image.shape == (200, 256, 3) and frame.meta["pixel_format"] == "Mono8"
        # the acquirer torn down from underneath (destroy) is recovered too
        cam.acquirer.destroy()
        assert cam.grab(3.0).image.shape == (200, 256, 3) and cam.reopen_count == 2
        # lost while configuring: reopened, and the new settings land on the new acquirer
        cam.acquirer.device.close()
        report = cam.configure(CameraSettings(pixel_format="RGBa8", width=300, height=300))
        assert report.applied == {"pixel_format": "RGBa8", "width": 300, "height": 300}
        assert cam.reopen_count == 3
        assert cam.grab(3.0).image.shape == (300, 300, 3)
    finally:
        cam.close()


def test_device_that_stays_gone_raises_camera_lost(keepalive):
    cam = _camera("VikyTL_DEV_green", reopen_attempts=2, reopen_backoff_s=0.5)
    other = _camera("2")
    try:
        cam.grab(3.0)
        cam.acquirer.device.close()
        cam.device_selector = "serial-that-is-unplugged"  # it never comes back
        t0 = cam.clock.now()
        with pytest.raises(CameraLost, match="2 reopen attempts failed"):
            cam.grab(3.0)
        assert cam.clock.now() - t0 == pytest.approx(0.5)  # backoff waited on the clock
        cam.device_selector = "VikyTL_DEV_green"  # plugged back in
        assert cam.grab(3.0).image.shape[2] == 3
        # the other camera's acquirer died in the device-list refresh; it recovers
        assert other.acquirer is None or not other.acquirer.is_valid()
        assert other.grab(3.0).image.shape[2] == 3 and other.reopen_count == 1
    finally:
        cam.close()
        other.close()


def test_list_devices(keepalive):
    devices = list_devices(CTI)
    assert [d["serial_number"] for d in devices] == ["0", "1", "2"]
    assert [d["index"] for d in devices] == [0, 1, 2]
    assert {d["model"] for d in devices} == {"Viky"}
    assert devices[2]["id_"] == "VikyTL_DEV_blue"


def test_grab_before_open_is_an_error():
    cam = GenICamCamera("c", CTI, 0, VirtualClock())
    with pytest.raises(CameraError, match="not open"):
        cam.grab(1.0)


# --- pixel formats (pure conversions) -------------------------------------------------

_RGB = np.array([200, 100, 30], np.uint8)
_PATTERN = {"RG": "RGGB", "GR": "GRBG", "GB": "GBRG", "BG": "BGGR"}


def _mosaic(h, w, cell):
    """A uniform _RGB scene seen through a Bayer filter whose top-left cell is `cell`."""
    m = np.zeros((h, w), np.uint8)
    for i, ch in enumerate(cell):
        m[i // 2::2, i % 2::2] = _RGB["RGB".index(ch)]
    return m


@pytest.mark.parametrize("pattern", list(_PATTERN))
def test_bayer_patterns_demosaic_to_the_scene_colour(pattern):
    raw = _mosaic(8, 10, _PATTERN[pattern])
    rgb = to_rgb8(raw.reshape(-1), 10, 8, f"Bayer{pattern}8")
    assert rgb.shape == (8, 10, 3)
    assert np.abs(rgb[2:6, 2:8].astype(int) - _RGB).max() <= 1
    raw16 = (raw.astype(np.uint16) << 4).reshape(-1)  # 12-bit samples
    rgb12 = to_rgb8(raw16, 10, 8, f"Bayer{pattern}12")
    assert np.abs(rgb12[2:6, 2:8].astype(int) - _RGB).max() <= 1


def test_colour_and_mono_layouts():
    h, w = 3, 4
    rgb = np.random.default_rng(1).integers(0, 255, (h, w, 3), dtype=np.uint8)
    assert np.array_equal(to_rgb8(rgb.reshape(-1), w, h, "RGB8"), rgb)
    assert np.array_equal(to_rgb8(rgb[..., ::-1].copy().reshape(-1), w, h, "BGR8"), rgb)
    rgba = np.concatenate([rgb, np.full((h, w, 1), 255, np.uint8)], axis=2)
    out = to_rgb8(rgba.reshape(-1), w, h, "RGBa8")
    assert np.array_equal(out, rgb)
    rgba[0, 0, 0] ^= 0xFF
    assert out[0, 0, 0] != rgba[0, 0, 0], "the result must not view the buffer"
    bgra = np.concatenate([rgb[..., ::-1], rgba[..., 3:]], axis=2)
    assert np.array_equal(to_rgb8(bgra.reshape(-1), w, h, "BGRa8"), rgb)
    mono16 = np.array([[0, 1023, 512, 256]], np.uint16)
    grey = to_rgb8(mono16.reshape(-1), 4, 1, "Mono10")
    assert grey[0, :, 1].tolist() == [0, 255, 128, 64]
    assert cv2.cvtColor(to_rgb8(rgb[..., 0].reshape(-1), w, h, "Mono8"),
                        cv2.COLOR_RGB2GRAY).tolist() == rgb[..., 0].tolist()


def test_unsupported_and_short_buffers_name_the_problem():
    with pytest.raises(UnsupportedPixelFormat, match="'YCbCr422_8'.*Mono8") as info:
        to_rgb8(np.zeros(32, np.uint8), 4, 4, "YCbCr422_8")
    assert isinstance(info.value, CameraError)
    with pytest.raises(UnsupportedPixelFormat, match="BayerXY8"):
        to_rgb8(np.zeros(16, np.uint8), 4, 4, "BayerXY8")
    with pytest.raises(CameraError, match="RGB8 buffer holds 10 samples"):
        to_rgb8(np.zeros(10, np.uint8), 4, 4, "RGB8")
    assert "BayerGB10" in SUPPORTED and "RGBa8" in SUPPORTED
