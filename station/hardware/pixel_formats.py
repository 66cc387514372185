"""Turn a GenICam buffer (flat pixel data + PFNC format name) into an H x W x 3 RGB8 image.

The rest of the station sees one image type whatever the camera streams, so the
conversion lives in one place, keyed by the PFNC name the device reports. The input
array is never returned or viewed: the result is always a fresh copy, because the
caller hands the acquisition buffer back to the producer right after.

GenICam names a Bayer pattern by its top-left 2 x 2 cell read row-wise (BayerRG: R G /
G B); OpenCV names it by the second row's second and third pixels, hence the swapped
codes below (checked by a test that mosaics a known colour).
"""

from __future__ import annotations

import cv2
import numpy as np

from station.hardware.protocols import CameraError


class UnsupportedPixelFormat(CameraError):
    """The device streams a pixel format this driver cannot turn into RGB8."""


_BAYER_CV = {
    "RG": cv2.COLOR_BayerBG2RGB,
    "GR": cv2.COLOR_BayerGB2RGB,
    "GB": cv2.COLOR_BayerGR2RGB,
    "BG": cv2.COLOR_BayerRG2RGB,
}

# PFNC name -> (samples per pixel, significant bits). Unpacked formats only: an
# N-bit format with N > 8 arrives as uint16 per sample (harvesters' own view).
_MONO = {"Mono8": 8, "Mono10": 10, "Mono12": 12, "Mono14": 14, "Mono16": 16}
_COLOUR = {"RGB8": ("RGB", 3), "BGR8": ("BGR", 3), "RGBa8": ("RGB", 4), "BGRa8": ("BGR", 4)}
_BAYER_BITS = (8, 10, 12, 16)

SUPPORTED = tuple(
    list(_MONO) + list(_COLOUR)
    + [f"Bayer{p}{b}" for p in _BAYER_CV for b in _BAYER_BITS]
)


def _to_8bit(samples: np.ndarray, bits: int) -> np.ndarray:
    if bits == 8:
        return samples.astype(np.uint8, copy=True)
    return (samples.astype(np.uint16) >> (bits - 8)).astype(np.uint8)


def _plane(data: np.ndarray, width: int, height: int, channels: int, bits: int,
           pixel_format: str) -> np.ndarray:
    dtype = np.uint8 if bits == 8 else np.uint16
    flat = np.asarray(data).reshape(-1)
    if flat.dtype != dtype:
        # Producers may hand the payload over as raw bytes; reinterpret them.
        flat = flat.view(np.uint8)[: flat.nbytes - flat.nbytes % np.dtype(dtype).itemsize]
        flat = flat.view(dtype)
    need = width * height * channels
    if flat.size < need:
        raise CameraError(
            f"{pixel_format} buffer holds {flat.size} samples, {width}x{height}x{channels}"
            f" = {need} expected (truncated payload or wrong Width/Height)")
    shape = (height, width, channels) if channels > 1 else (height, width)
    return flat[:need].reshape(shape)


def to_rgb8(data: np.ndarray, width: int, height: int, pixel_format: str) -> np.ndarray:
    """A new H x W x 3 uint8 RGB array from a buffer's pixel data.

    Raises UnsupportedPixelFormat naming the format (and the ones that are supported)
    for anything else, and CameraError when the data is shorter than width x height.
    """
    if width <= 0 or height <= 0:
        raise CameraError(f"{pixel_format} buffer reports a {width}x{height} image")
    if pixel_format in _MONO:
        bits = _MONO[pixel_format]
        grey = _to_8bit(_plane(data, width, height, 1, bits, pixel_format), bits)
        return np.repeat(grey[:, :, None], 3, axis=2)
    if pixel_format in _COLOUR:
        order, channels = _COLOUR[pixel_format]
        pix = _plane(data, width, height, channels, 8, pixel_format)[:, :, :3]
        if order == "BGR":
            pix = pix[:, :, ::-1]
        return np.ascontiguousarray(pix, dtype=np.uint8).copy()
    if pixel_format.startswith("Bayer") and len(pixel_format) > 7:
        pattern, bits_txt = pixel_format[5:7], pixel_format[7:]
        if pattern in _BAYER_CV and bits_txt.isdigit() and int(bits_txt) in _BAYER_BITS:
            bits = int(bits_txt)
            raw = _to_8bit(_plane(data, width, height, 1, bits, pixel_format), bits)
            return cv2.cvtColor(np.ascontiguousarray(raw), _BAYER_CV[pattern])
    raise UnsupportedPixelFormat(
        f"pixel format {pixel_format!r} cannot be converted to RGB8; supported: "
        + ", ".join(SUPPORTED) + " (set PixelFormat to one of them in the camera settings)")
