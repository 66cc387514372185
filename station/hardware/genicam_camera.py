"""GenICam cameras through harvesters: the station's real `Camera` driver.

Any GenTL producer (.cti) works; tests and demos use the `viky.cti` producer that ships
in the genicam wheel (`genicam_producer_path()`), a real GenTL stack with three
simulated devices. One `Harvester` is shared per producer file in the process
(`_ProducerPool`), because a GenTL library is initialised once per process and
`Harvester.update()` invalidates every acquirer it made.

Why the grab does what it does:
- Free-running devices keep filling the producer's buffer queue, so a frame fetched
  after the turntable settled could have been exposed while it was still moving. The
  grab first hands every already-filled buffer back (`drained` in the frame's meta),
  then fires a software trigger where the device has one, then fetches.
- The image is converted (copied) before the buffer is requeued: the producer may
  overwrite the buffer the moment it is back in its queue.
- A device that went away shows up as a GenTL/GenApi error on fetch, start or node
  access (typically InvalidHandle). The driver then destroys the acquirer, creates it
  again (refreshing the producer's device list from the second attempt on), re-applies
  the last settings and grabs again; after `reopen_attempts` failures: CameraLost.
  Several timeouts in a row are treated the same way (an unplugged GigE camera often
  just goes silent).
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
from dataclasses import replace
from typing import Any, Callable, Iterator, TypeVar

from genicam import genapi, gentl
from harvesters.core import Harvester

from station.clock import Clock
from station.hardware.pixel_formats import to_rgb8
from station.hardware.protocols import (
    CameraError, CameraLost, CameraSettings, CameraTimeout, ConfigureReport, Frame,
)

log = logging.getLogger(__name__)
T = TypeVar("T")

_GENICAM_ERRORS = (gentl.GenericException, genapi.GenericException)
_DRAIN_FETCH_S = 0.001
_MAX_DRAIN = 64


def genicam_producer_path() -> str:
    """Path of the `viky.cti` GenTL producer shipped in the genicam wheel."""
    import genicam

    path = os.path.join(os.path.dirname(genicam.__file__), "viky.cti")
    if not os.path.isfile(path):
        raise CameraError(f"the genicam package at {os.path.dirname(genicam.__file__)} has no"
                          " viky.cti (reinstall the 'genicam' wheel)")
    return path


class _DeviceGone(Exception):
    """Internal: the acquirer is unusable (device lost or acquirer invalidated)."""


class _Producer:
    """One Harvester over one .cti file, shared by the cameras that use it."""

    def __init__(self, cti_path: str) -> None:
        self.cti_path = cti_path
        self.lock = threading.RLock()
        self.users = 0
        self.generation = 0  # bumped by refresh(): acquirers from older ones are dead
        self.harvester = Harvester()
        try:
            self.harvester.add_file(cti_path, check_existence=True, check_validity=True)
        except (OSError, *_GENICAM_ERRORS) as exc:
            self.harvester.reset()
            raise CameraError(f"cannot load GenTL producer {cti_path}: {exc}") from exc
        self.harvester.update()

    def refresh(self) -> None:
        """Re-enumerate devices (finds a re-plugged camera; invalidates all acquirers)."""
        with self.lock:
            try:
                self.harvester.update()
            except _GENICAM_ERRORS as exc:
                log.warning("device list refresh of %s failed: %s", self.cti_path, exc)
            self.generation += 1


class _ProducerPool:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._producers: dict[str, _Producer] = {}

    def acquire(self, cti_path: str) -> _Producer:
        key = os.path.realpath(cti_path)
        with self._lock:
            prod = self._producers.get(key)
            if prod is None:
                if not os.path.isfile(key):
                    raise CameraError(f"GenTL producer file {cti_path} does not exist")
                prod = _Producer(key)
                self._producers[key] = prod
            prod.users += 1
            return prod

    def release(self, prod: _Producer) -> None:
        with self._lock:
            prod.users -= 1
            if prod.users <= 0:
                self._producers.pop(prod.cti_path, None)
                with prod.lock:
                    prod.harvester.reset()


_POOL = _ProducerPool()


@contextlib.contextmanager
def hold_producer(cti_path: str) -> Iterator[None]:
    """Keep a producer loaded while cameras on it come and go (a loaded .cti is reused)."""
    prod = _POOL.acquire(cti_path)
    try:
        yield
    finally:
        _POOL.release(prod)


def select_device(infos: list, sel: int | str | dict[str, str], where: str) -> Any:
    """The one device info that `sel` names: an index, a string matched against serial
    number, id, user-defined name, then model, or a dict of fields; CameraError otherwise."""
    listing = ", ".join(_describe(i) for i in infos) or "none"
    if isinstance(sel, bool) or not isinstance(sel, (int, str, dict)):
        raise CameraError(f"{where}: device_selector must be an index, a string or a"
                          f" dict, not {sel!r}")
    if isinstance(sel, int):
        if 0 <= sel < len(infos):
            return infos[sel]
        raise CameraError(f"{where}: no device at index {sel}; devices: {listing}")
    if isinstance(sel, dict):
        hits = [i for i in infos
                if all(str(_info_value(i, k)) == str(v) for k, v in sel.items())]
    else:
        hits = []
        for key in ("serial_number", "id_", "user_defined_name", "model"):
            hits = [i for i in infos if _info_value(i, key) == sel]
            if hits:
                break
    if len(hits) == 1:
        return hits[0]
    what = "several devices match" if hits else "no device matches"
    raise CameraError(f"{where}: {what} selector {sel!r}; devices: {listing}")


def resolve_device(cti_path: str, sel: int | str | dict[str, str], where: str = "") -> int:
    """Index of the device that `sel` opens on this producer (CameraError if none / several)."""
    prod = _POOL.acquire(cti_path)
    try:
        with prod.lock:
            infos = list(prod.harvester.device_info_list)
            return infos.index(select_device(infos, sel, where or cti_path))
    finally:
        _POOL.release(prod)


def list_devices(cti_path: str) -> list[dict[str, Any]]:
    """What the producer offers (index, serial_number, model, vendor, id_, name,
    access_status), e.g. for `station` config checks and the technician."""
    prod = _POOL.acquire(cti_path)
    try:
        with prod.lock:
            return [{"index": i, **{k: _info_value(info, k) for k in
                                    ("serial_number", "model", "vendor", "id_",
                                     "user_defined_name", "access_status")}}
                    for i, info in enumerate(prod.harvester.device_info_list)]
    finally:
        _POOL.release(prod)


def _describe(info: Any) -> str:
    fields = []
    for key in ("serial_number", "model", "id_", "user_defined_name"):
        try:
            value = getattr(info, key, None)
        except _GENICAM_ERRORS:
            value = None
        if value:
            fields.append(f"{key}={value}")
    return "(" + ", ".join(fields) + ")"


def _info_value(info: Any, key: str) -> Any:
    try:
        return getattr(info, key, None)
    except _GENICAM_ERRORS:
        return None


class GenICamCamera:
    """A GenICam device on a GenTL producer, selected by index, serial, id, name or model.

    `device_selector`: an int (index in the producer's device list), a string matched in
    turn against serial_number, id_, user_defined_name and model (the first key that
    matches exactly one device wins), or a dict of device-info fields that must all
    match. `extra_nodes` are vendor nodes (name -> value) written on every configure,
    e.g. {"AcquisitionFrameRate": 5.0}.
    """

    def __init__(self, name: str, cti_path: str, device_selector: int | str | dict[str, str],
                 clock: Clock, reopen_attempts: int = 3, reopen_backoff_s: float = 0.2,
                 timeouts_before_reopen: int = 3,
                 extra_nodes: dict[str, Any] | None = None) -> None:
        self.name = name
        self.cti_path = cti_path
        self.device_selector = device_selector
        self.clock = clock
        self.reopen_attempts = int(reopen_attempts)
        self.reopen_backoff_s = float(reopen_backoff_s)
        self.timeouts_before_reopen = int(timeouts_before_reopen)
        self.extra_nodes = dict(extra_nodes or {})
        self.reopen_count = 0  # successful recoveries, for the daemon's health report
        self._lock = threading.RLock()
        self._producer: _Producer | None = None
        self._ia = None
        self._generation = -1
        self._settings = CameraSettings()
        self._trigger_active = False
        self._timeouts_in_row = 0
        self._pending: tuple[float, int] | None = None  # (trigger instant, buffers drained) not yet collected
        self.device_info: dict[str, Any] = {}

    # --- life cycle -----------------------------------------------------------------

    def open(self) -> None:
        with self._lock:
            if self._producer is None:
                self._producer = _POOL.acquire(self.cti_path)
            if self._ia is None:
                try:
                    self._create()
                except CameraError:
                    self.close()
                    raise

    def close(self) -> None:
        with self._lock:
            self._pending = None
            self._teardown()
            if self._producer is not None:
                _POOL.release(self._producer)
                self._producer = None

    def __enter__(self) -> "GenICamCamera":
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def acquirer(self):
        """The harvesters ImageAcquirer in use (diagnostics and fault-injection tests)."""
        return self._ia

    def _find_device(self, harvester: Harvester) -> Any:
        return select_device(list(harvester.device_info_list), self.device_selector,
                             f"camera {self.name!r} on {self.cti_path}")

    def _create(self) -> None:
        prod = self._producer
        assert prod is not None
        with prod.lock:
            info = self._find_device(prod.harvester)
            try:
                self._ia = prod.harvester.create(info)
            except (ValueError, *_GENICAM_ERRORS) as exc:
                raise CameraError(f"camera {self.name!r}: cannot open {_describe(info)}:"
                                  f" {exc}") from exc
            self._generation = prod.generation
        self.device_info = {k: _info_value(info, k)
                            for k in ("serial_number", "model", "vendor", "id_")}
        self._trigger_active = False
        self._timeouts_in_row = 0

    def _teardown(self) -> None:
        """Destroy the acquirer; after a device loss destroy fails half way, so close
        whatever handles it left open (else the device stays 'in use')."""
        ia, self._ia = self._ia, None
        if ia is None:
            return
        device = ia.device
        streams = list(ia.data_streams or [])
        for _ in range(2):
            try:
                ia.destroy()
                break
            except _GENICAM_ERRORS as exc:
                log.debug("camera %s: destroy after failure: %s", self.name, exc)
        for handle in [*streams, device]:
            try:
                if handle is not None and handle.is_open():
                    handle.close()
            except _GENICAM_ERRORS as exc:
                log.debug("camera %s: closing a stale handle: %s", self.name, exc)

    # --- configuration --------------------------------------------------------------

    def configure(self, settings: CameraSettings) -> ConfigureReport:
        """Write the settings the device has; the report says what was not set and why.

        Acquisition is stopped while nodes are written (many devices lock Width, Height
        and PixelFormat while streaming); the next grab starts it again.
        """
        with self._lock:
            self._require_open()
            self._settings = replace(settings)
            try:
                return self._apply(settings)
            except _DeviceGone as exc:
                cause = exc.__cause__ or exc
            return self._recover(cause, lambda: self._apply(settings))[0]

    def _apply(self, settings: CameraSettings) -> ConfigureReport:
        ia = self._live_acquirer()
        try:
            if ia.is_acquiring():
                ia.stop()
            nm = ia.remote_device.node_map
        except _GENICAM_ERRORS as exc:
            raise _DeviceGone(str(exc)) from exc
        report = ConfigureReport()
        plan: list[tuple[str, str, Any]] = [
            ("pixel_format", "PixelFormat", settings.pixel_format),
            ("width", "Width", settings.width),
            ("height", "Height", settings.height),
        ]
        for key, node, value in plan:
            if value is not None:
                self._write(nm, key, node, value, report)
        if settings.exposure_us is not None:
            self._set_if_present(nm, "ExposureAuto", "Off")
            self._write(nm, "exposure_us", "ExposureTime", float(settings.exposure_us), report)
        if settings.gain_db is not None:
            self._set_if_present(nm, "GainAuto", "Off")
            self._write(nm, "gain_db", "Gain", float(settings.gain_db), report)
        if settings.trigger is not None:
            self._configure_trigger(nm, bool(settings.trigger), report)
        for node, value in self.extra_nodes.items():
            self._write(nm, node, node, value, report)
        return report

    def _write(self, nm: Any, key: str, node_name: str, value: Any,
               report: ConfigureReport) -> bool:
        try:
            if not nm.has_node(node_name):
                report.unsupported[key] = f"the device has no {node_name} node"
                return False
            node = nm.get_node(node_name)
            if not genapi.is_writable(node):
                report.unsupported[key] = f"{node_name} is not writable now"
                return False
            lo, hi = getattr(node, "min", None), getattr(node, "max", None)
            if isinstance(value, (int, float)) and lo is not None and hi is not None \
                    and not lo <= value <= hi:
                report.unsupported[key] = f"{node_name}={value} is out of range [{lo}, {hi}]"
                return False
            node.value = value
            report.applied[key] = node.value
            return True
        except (genapi.OutOfRangeException, genapi.InvalidArgumentException,
                genapi.AccessException, genapi.PropertyException) as exc:
            report.unsupported[key] = f"{node_name}={value!r} rejected by the device: {exc}"
            return False
        except _GENICAM_ERRORS as exc:
            raise _DeviceGone(str(exc)) from exc

    def _set_if_present(self, nm: Any, node_name: str, value: Any) -> None:
        try:
            if nm.has_node(node_name) and genapi.is_writable(nm.get_node(node_name)):
                nm.get_node(node_name).value = value
        except (genapi.InvalidArgumentException, genapi.OutOfRangeException,
                genapi.AccessException) as exc:
            log.debug("camera %s: %s=%s not set: %s", self.name, node_name, value, exc)

    def _configure_trigger(self, nm: Any, on: bool, report: ConfigureReport) -> None:
        self._trigger_active = False
        if not nm.has_node("TriggerMode"):
            if on:
                report.unsupported["trigger"] = ("the device has no TriggerMode node;"
                                                 " grabbing free-running frames")
            else:
                report.applied["trigger"] = False
            return
        if not on:
            if self._write(nm, "trigger", "TriggerMode", "Off", report):
                report.applied["trigger"] = False
            return
        missing = [n for n in ("TriggerSource", "TriggerSoftware") if not nm.has_node(n)]
        if missing:
            report.unsupported["trigger"] = (f"the device has no {' / '.join(missing)} node;"
                                             " grabbing free-running frames")
            return
        sub = ConfigureReport()
        self._set_if_present(nm, "TriggerSelector", "FrameStart")
        ok = (self._write(nm, "source", "TriggerSource", "Software", sub)
              and self._write(nm, "mode", "TriggerMode", "On", sub))
        if ok:
            report.applied["trigger"] = True
            self._trigger_active = True
        else:
            report.unsupported["trigger"] = "; ".join(sub.unsupported.values())

    # --- grabbing -------------------------------------------------------------------

    def grab(self, timeout_s: float) -> Frame:
        """One fresh frame as H x W x 3 RGB8; CameraTimeout, or CameraLost when the
        device is gone and could not be reopened."""
        with self._lock:
            self._require_open()
            if self._timeouts_in_row >= self.timeouts_before_reopen:
                cause: BaseException = CameraTimeout(f"{self._timeouts_in_row} timeouts in a row")
            else:
                try:
                    return self._grab_once(timeout_s)
                except _DeviceGone as exc:
                    cause = exc.__cause__ or exc
            frame, attempt = self._recover(cause, lambda: self._reapply_and_grab(timeout_s))
            frame.meta["reopened_after_attempts"] = attempt
            return frame

    def trigger_exposure(self) -> None:
        """Start an exposure now: stale buffers handed back, then the software trigger (a
        free-running camera is not triggered; `collect` takes its next frame). A device
        lost here is left to `collect`, which reopens it and grabs afresh."""
        with self._lock:
            self._require_open()
            self._pending = None
            try:
                drained = self._start_exposure(self._live_acquirer())
            except _DeviceGone:
                return
            self._pending = (self.clock.now(), drained)

    def collect(self, timeout_s: float) -> Frame:
        """The frame of the last `trigger_exposure`, stamped at the trigger; without one
        pending (never triggered, or the device was lost meanwhile) a `grab`."""
        with self._lock:
            pending, self._pending = self._pending, None
            if self._timeouts_in_row >= self.timeouts_before_reopen:
                pending = None  # a camera that stays silent: grab reopens it, as it does for grab
        if pending is None:
            return self.grab(timeout_s)
        t_trigger, drained = pending
        with self._lock:
            try:
                frame = self._fetch(self._live_acquirer(), timeout_s, drained)
            except _DeviceGone as exc:
                frame, attempt = self._recover(exc.__cause__ or exc, lambda: self._reapply_and_grab(timeout_s))
                frame.meta["reopened_after_attempts"] = attempt
                return frame
        frame.timestamp = t_trigger
        return frame

    def _reapply_and_grab(self, timeout_s: float) -> Frame:
        self._apply(self._settings)
        return self._grab_once(timeout_s)

    def _recover(self, cause: BaseException, action: Callable[[], T]) -> tuple[T, int]:
        """Recreate the acquirer (refreshing the device list from the second try on)
        and run `action` on it; CameraLost after `reopen_attempts` failures."""
        log.warning("camera %s: device lost (%s); reopening", self.name, cause)
        for attempt in range(1, self.reopen_attempts + 1):
            if attempt > 1:
                self.clock.sleep(self.reopen_backoff_s * (attempt - 1))
            try:
                self._teardown()
                if attempt > 1:
                    self._producer.refresh()
                self._create()
                result = action()
            except _DeviceGone as exc:
                cause = exc.__cause__ or exc
                continue
            except CameraError as exc:  # not found yet, timeout on the new acquirer ...
                cause = exc
                continue
            self.reopen_count += 1
            log.info("camera %s: reopened after %d attempt(s)", self.name, attempt)
            return result, attempt
        self._teardown()
        raise CameraLost(
            f"camera {self.name!r} ({self.device_selector!r} on {self.cti_path}) is lost:"
            f" {cause}; {self.reopen_attempts} reopen attempts failed -- check its cable"
            " and power") from cause

    def _require_open(self) -> None:
        if self._producer is None:
            raise CameraError(f"camera {self.name!r} is not open (call open() first)")

    def _live_acquirer(self) -> Any:
        ia = self._ia
        if ia is None or not ia.is_valid() or self._generation != self._producer.generation:
            raise _DeviceGone("the image acquirer was invalidated")
        return ia

    def _grab_once(self, timeout_s: float) -> Frame:
        ia = self._live_acquirer()
        return self._fetch(ia, timeout_s, self._start_exposure(ia))

    def _start_exposure(self, ia: Any) -> int:
        """Acquisition running, stale buffers handed back (their count returned), then the
        software trigger where it is on; _DeviceGone."""
        try:
            if not ia.is_acquiring():
                ia.start()
            drained = self._drain(ia)
            if self._trigger_active:
                ia.remote_device.node_map.TriggerSoftware.execute()
        except _GENICAM_ERRORS as exc:
            raise _DeviceGone(str(exc)) from exc
        except IndexError as exc:  # harvesters: acquirer lost its data streams
            raise _DeviceGone("the acquirer has no data stream") from exc
        return drained

    def _fetch(self, ia: Any, timeout_s: float, drained: int) -> Frame:
        """The next buffer as a frame stamped now; CameraTimeout, _DeviceGone."""
        try:
            try:
                buffer = ia.fetch(timeout=max(float(timeout_s), 1e-3))
            except gentl.TimeoutException as exc:
                self._timeouts_in_row += 1
                raise CameraTimeout(f"camera {self.name!r}: no frame within {timeout_s} s"
                                    f" ({self._timeouts_in_row} in a row)") from exc
            with buffer:
                comp = buffer.payload.components[0]
                fmt = comp.data_format
                image = to_rgb8(comp.data, comp.width, comp.height, fmt)
        except _GENICAM_ERRORS as exc:
            raise _DeviceGone(str(exc)) from exc
        except IndexError as exc:  # harvesters: acquirer lost its data streams
            raise _DeviceGone("the acquirer has no data stream") from exc
        self._timeouts_in_row = 0
        return Frame(image=image, timestamp=self.clock.now(), camera=self.name,
                     meta={"pixel_format": fmt, "drained": drained, **self.device_info})

    @staticmethod
    def _drain(ia: Any) -> int:
        """Hand back buffers filled before this grab (they may predate the settle)."""
        count = 0
        while count < _MAX_DRAIN:
            stale = ia.try_fetch(timeout=_DRAIN_FETCH_S)
            if stale is None:
                break
            stale.queue()
            count += 1
        return count
