"""A scan's views as the reconstruction uses them: image, undistorted, with its camera.

Input is any object with the fields of `station.scan.cameras.ViewCamera` (camera, view,
image_path, encoder_deg, model: a `CameraModel` with intrinsics at the image size and
the pose world -> camera in the plant frame at that view). A view whose image is
missing, unreadable or of the wrong size is reported and left out, never a crash: the
loader returns the views it could use and the list of problems, one dict per view left
out, and the caller decides whether enough remain.

Undistortion resamples the image onto the same camera matrix without distortion, so
everything downstream (masks, carving, colour) projects with a plain pinhole.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from station.camera_model import CameraModel, Intrinsics


@dataclass
class LoadedView:
    camera: str
    view: int
    image_path: Path
    model: CameraModel  # pinhole, no distortion: the undistorted image's camera
    image: np.ndarray  # (H, W, 3) uint8 RGB, undistorted


class ViewError(ValueError):
    """One view cannot be used (the message names its file and why)."""


_maps: OrderedDict[tuple, tuple[np.ndarray, np.ndarray]] = OrderedDict()
_maps_lock = threading.Lock()


def _undistort_maps(intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    key = (intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy, tuple(intr.dist))
    with _maps_lock:
        m = _maps.get(key)
        if m is None:
            dist = np.asarray((tuple(intr.dist) + (0.0,) * 5)[:5], np.float64)
            m = cv2.initUndistortRectifyMap(intr.K, dist, None, intr.K, (intr.width, intr.height), cv2.CV_16SC2)
            _maps[key] = m
            while len(_maps) > 4:
                _maps.popitem(last=False)
        return m


def pinhole(model: CameraModel) -> CameraModel:
    """The same camera without lens distortion (what the undistorted image obeys)."""
    i = model.intrinsics
    return CameraModel(Intrinsics(i.width, i.height, i.fx, i.fy, i.cx, i.cy, (0.0,) * 5), model.pose)


def undistort(image: np.ndarray, intr: Intrinsics) -> np.ndarray:
    if not any(abs(d) > 0 for d in intr.dist):
        return image
    m1, m2 = _undistort_maps(intr)
    return cv2.remap(image, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def read_image(view) -> np.ndarray:
    """The view's image as (H, W, 3) uint8 RGB, checked against its camera's size."""
    path = Path(view.image_path)
    if not path.is_file():
        raise ViewError(f"{path}: image missing")
    im = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if im is None:
        raise ViewError(f"{path}: cannot decode the image (corrupt or not an image)")
    intr = view.model.intrinsics
    if (im.shape[1], im.shape[0]) != (intr.width, intr.height):
        raise ViewError(f"{path}: image is {im.shape[1]}x{im.shape[0]}, its camera "
                        f"{view.camera!r} is calibrated for {intr.width}x{intr.height}")
    return cv2.cvtColor(im, cv2.COLOR_BGR2RGB)


def load_view(view) -> LoadedView:
    """Read and undistort one view; raises ViewError."""
    im = read_image(view)
    return LoadedView(view.camera, int(view.view), Path(view.image_path), pinhole(view.model),
                      undistort(im, view.model.intrinsics))


def problem(view, error: Exception) -> dict:
    return {"camera": str(getattr(view, "camera", "?")), "view": getattr(view, "view", None),
            "image": str(getattr(view, "image_path", "")), "reason": str(error)}


def load_views(views) -> tuple[list[LoadedView], list[dict]]:
    """(views that loaded, problems of those left out)."""
    ok, problems = [], []
    for v in views:
        try:
            ok.append(load_view(v))
        except (ViewError, OSError, cv2.error) as e:
            problems.append(problem(v, e))
    return ok, problems
