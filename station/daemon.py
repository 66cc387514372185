"""The scan daemon: owns the hardware, runs the state machine, the scan loop and the panel.

Why the scan loop polls by hand instead of calling `turntable.move_by`: stop and e-stop
must reach the motor at once, ahead of anything queued. So a step is `start_move_by`,
then a loop of (panel keys, turntable status, clock sleep); the moment a stop or e-stop
key is read, `turntable.stop()` / `estop()` goes on the wire, before the next status
poll. The settle wait checks the keys between its frames the same way.

What the daemon never does: reconstruct. A finished scan is registered and queued
(SQLite); `station worker` does the rest. A scan that is interrupted (fault, e-stop,
crash, SIGTERM) keeps status "scanning" so that start-up (or the operator after
acknowledging) finds it and resumes from the first missing view after re-homing, or
closes it as incomplete. An operator's stop closes it as incomplete; a file that cannot
be written (disk full) ends it as failed.
"""

from __future__ import annotations

import errno
import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from station.capture import Capturer
from station.clock import Clock, RealClock
from station.config import Profile, StationConfig
from station.hardware.protocols import Camera, FrontPanel, HardwareError, TurntableFault
from station.machine import CommandRefused, StationMachine
from station.panel_ui import Command, PanelUI
from station.scan.folder import ScanFolder, ScanFolderError, ScanWriteError, find_interrupted
from station.scan.resume import begin_resume, cleanup_staging, close_incomplete

log = logging.getLogger("station.daemon")


class ScanInterrupted(Exception):
    """The scan loop was left early: `kind` is "stop", "estop" or "shutdown"."""

    def __init__(self, kind: str, message: str):
        self.kind = kind
        super().__init__(message)


@dataclass
class Devices:
    """What the daemon drives; built by station.hardware.factory."""

    turntable: object  # Turntable + Lights (+ clear_fault, close)
    cameras: dict[str, Camera]
    panel: FrontPanel | None = None
    closers: list[Callable[[], None]] = field(default_factory=list)
    # files every new scan folder gets at creation ({relative path: bytes}), e.g. the
    # simulator's ground_truth.json: the daemon adds them without knowing what they are
    scan_files: list[Callable[[], dict[str, bytes]]] = field(default_factory=list)

    def close(self) -> None:
        for c in [*self.cameras.values(), self.panel, self.turntable]:
            close = getattr(c, "close", None)
            if close is not None:
                try:
                    close()
                except (HardwareError, OSError) as e:
                    log.warning("closing %s: %s", type(c).__name__, e)
        for fn in self.closers:
            fn()


@dataclass
class ScanOutcome:
    folder: ScanFolder
    status: str  # "complete", "incomplete", "failed", "interrupted"
    message: str
    job_id: int | None = None
    views_done: int = 0


class Daemon:
    """One station: call `start_up()` then `run()` (the service) or `scan(...)` (one scan)."""

    def __init__(self, station: StationConfig, profile: Profile, devices: Devices, clock: Clock,
                 data_dir: Path | None = None, resume_policy: str = "ask", settle_width: int = 320,
                 settle_mode: str | None = None, fixed_delay_s: float | None = None,
                 notifier=None, views: int | None = None, idle_poll_s: float = 0.05,
                 on_progress: Callable[[int, int, str], None] | None = None,
                 calibration_now: Callable[[], float] = time.time, queue_jobs: bool = True) -> None:
        if resume_policy not in ("ask", "resume", "close"):
            raise ValueError(f"resume_policy must be ask, resume or close, got {resume_policy!r}")
        self.station, self.profile, self.devices, self.clock = station, profile, devices, clock
        self.data_dir = Path(data_dir if data_dir is not None else station.data_dir)
        self.resume_policy = resume_policy
        self.views = int(views or profile.scan.views)
        self.notifier = notifier
        self.watchdog = None
        self.idle_poll_s = idle_poll_s
        self.on_progress = on_progress
        self.calibration_now = calibration_now
        self.queue_jobs = queue_jobs
        tt = station.turntable
        self.poll_s = tt.poll_interval_s
        self.move_timeout_s = tt.move_timeout_s
        self.capturer = Capturer(devices.cameras, station, profile, clock, settle_width=settle_width,
                                 settle_mode=settle_mode, fixed_delay_s=fixed_delay_s)
        pc = station.panel
        self.ui = PanelUI(devices.panel, pc.width if pc else 20, pc.lines if pc else 4)
        self.machine = StationMachine(make_safe=self._make_safe, clock=clock, on_change=self._on_change)
        self._requests: queue.Queue[Command] = queue.Queue()
        self._terminate = threading.Event()
        self._lock = threading.Lock()
        self._status: dict = {}
        self._last_tick = time.monotonic()  # the main loop's last sign of life (the watchdog's view)
        self._commanded_deg = 0.0
        self.current: ScanFolder | None = None
        self.current_view = 0
        self.last_outcome: ScanOutcome | None = None
        self.last_fault = ""
        self.stop_key_at: float | None = None  # time.monotonic() when a stop/e-stop key was read
        self.timings = {"rotate": 0.0}
        self._registry = None
        self._queue = None
        self._opened = False
        self._update_status()

    # --- services -------------------------------------------------------------------
    @property
    def registry(self):
        if self._registry is None:
            from station.registry import Registry
            self._registry = Registry(self.data_dir)
        return self._registry

    @property
    def job_queue(self):
        if self._queue is None:
            from station.queue import JobQueue
            self._queue = JobQueue(self.data_dir)
        return self._queue

    def request(self, command: Command) -> None:
        """Thread-safe: queue a command (from the control socket, a signal, a test)."""
        self._requests.put(command)

    def control_actions(self) -> dict:
        """The panel's commands that the control socket offers (`station ack|stop|estop`),
        each queuing the same Command a key press would."""
        return {name: (lambda name=name: self.request(Command(name))) for name in ("ack", "stop", "estop")}

    def terminate(self, signum: int | None = None) -> None:
        """SIGTERM: finish (or checkpoint) the current view, leave the scan resumable, exit."""
        log.info("termination requested (signal %s)", signum)
        self._terminate.set()

    def status(self) -> dict:
        with self._lock:
            st = dict(self._status)
        st["loop_age_s"] = round(time.monotonic() - self._last_tick, 3)  # a stall shows here, not as a slow reply
        return st

    def _update_status(self) -> None:
        folder = self.current
        st = {"state": self.machine.state, "phase": self.machine.phase, "reason": self.machine.reason,
              "station": self.station.name, "profile": self.profile.name,
              "scan": folder.path.name if folder is not None else None,
              "view": self.current_view, "views": self.views, "fault": self.last_fault or None,
              "last_scan": (self.last_outcome.folder.path.name if self.last_outcome else None),
              "last_status": (self.last_outcome.status if self.last_outcome else None)}
        with self._lock:
            self._status = st
        if self.notifier is not None:
            text = f"{st['state']}" + (f" {st['scan']} view {st['view']}/{st['views']}" if st["scan"] else "")
            self.notifier.status(text)

    def _on_change(self, rec) -> None:
        if self.current is not None:
            try:
                self.current.append_event({"event": "state", "old": rec.old, "new": rec.new, "reason": rec.reason})
            except (ScanWriteError, ScanFolderError):
                pass
        self._update_status()

    def _tick(self) -> None:
        self._last_tick = time.monotonic()
        if self.watchdog is not None:
            self.watchdog.tick()
        self.ui.poll_last_result(lambda: self.registry, time.monotonic())  # the last scan's grade on Ready

    # --- safety ---------------------------------------------------------------------
    def _make_safe(self, state: str) -> None:
        """Entering fault / e-stop: motor stopped, lights off; never raises."""
        tt = self.devices.turntable
        try:
            if state == "estop":
                tt.estop()
            else:
                tt.stop()
        except (HardwareError, OSError) as e:
            log.error("making safe: cannot stop the turntable: %s", e)
        self._lights(False)

    def _lights(self, on: bool) -> None:
        chans = self.station.lights.channels
        wanted = set(self.profile.capture.lights) if on else set()
        try:
            self.devices.turntable.set_lights({ch: name in wanted for name, ch in chans.items()})
        except (HardwareError, OSError) as e:
            if on:
                raise
            log.error("cannot switch the lights off: %s", e)

    # --- operator input -------------------------------------------------------------
    def _commands(self) -> list[Command]:
        cmds = []
        if self.devices.panel is not None:
            keys = self.devices.panel.poll_keys()
            if keys:
                cmds += self.ui.handle(keys)
        while True:
            try:
                cmds.append(self._requests.get_nowait())
            except queue.Empty:
                break
        return cmds

    def _check_operator(self, moving: bool) -> None:
        """During a scan: act on stop / e-stop at once (on the wire now), refuse the rest."""
        for cmd in self._commands():
            if cmd.name == "estop":
                self.stop_key_at = time.monotonic()
                self.devices.turntable.estop()
                raise ScanInterrupted("estop", "e-stop pressed")
            if cmd.name == "stop":
                self.stop_key_at = time.monotonic()
                if moving:
                    self.devices.turntable.stop()
                    self._wait_at_rest()
                raise ScanInterrupted("stop", "stopped by the operator")
            self.ui.flash(str(CommandRefused({"start": "start_scan", "ack": "acknowledge"}.get(cmd.name, cmd.name),
                                             self.machine.state)))

    # --- start-up -------------------------------------------------------------------
    def start_up(self) -> list[ScanFolder]:
        """Open the cameras, home the turntable, look for interrupted scans; returns them."""
        self.ui.show_booting("starting")
        cleanup_staging(self.data_dir)
        try:
            self._open_devices()
            self.machine.fire("booted", "devices open")
            self._home("start-up")
        except HardwareError as e:
            self._fault(f"start-up: {e}")
            if self.notifier is not None:
                self.notifier.ready()  # up, showing the fault: the operator acknowledges
            return []
        interrupted = find_interrupted(self.data_dir)
        if self.notifier is not None:
            self.notifier.ready()
        self._offer_or_apply(interrupted)
        return interrupted

    def _open_devices(self) -> None:
        for cam in self.devices.cameras.values():
            cam.open()
        self.capturer.prepare()
        self._lights(False)
        self._opened = True

    def _home(self, why: str) -> None:
        self.ui.show_booting("homing")
        clear = getattr(self.devices.turntable, "clear_fault", None)
        if clear is not None:
            clear()
        self.devices.turntable.home()
        self._commanded_deg = 0.0
        self.machine.fire("homed", f"homed ({why})")

    def _offer_or_apply(self, interrupted: list[ScanFolder]) -> ScanOutcome | None:
        if not interrupted:
            self.ui.show_idle()
            return None
        folder = interrupted[0]
        if self.resume_policy == "resume":
            return self.resume(folder)
        if self.resume_policy == "close":
            for f in interrupted:
                close_incomplete(f, "closed at start-up (policy close)")
                self._register(f)
            self.ui.show_idle(f"closed {len(interrupted)} unfinished")
            return None
        doc = folder.status()
        nxt = folder.first_missing_view()  # by hash: a corrupt image is not a captured view
        self.ui.show_resume(folder.path.name, doc["plant_id"], nxt if nxt is not None else doc["views"], doc["views"])
        return None

    # --- the service loop -----------------------------------------------------------
    def run(self, max_scans: int | None = None) -> int:
        """The daemon's main loop until SIGTERM (or `max_scans` scans, for tests)."""
        from station.notify import SystemdNotifier, Watchdog

        if self.notifier is None:
            self.notifier = SystemdNotifier()
        if self.watchdog is None and self.notifier.watchdog_interval():
            self.watchdog = Watchdog(self.notifier)
            self.watchdog.start()
        try:
            if self.machine.state == "booting":
                self.start_up()
            done = 0
            while not self._terminate.is_set():
                self._tick()
                for cmd in self._commands():
                    outcome = self.handle(cmd)
                    if outcome is not None:
                        done += 1
                if max_scans is not None and done >= max_scans:
                    break
                self.clock.sleep(self.idle_poll_s)
                if not isinstance(self.clock, RealClock):
                    time.sleep(0.002)  # a simulated clock: let the simulators' threads run
        finally:
            self.notifier.stopping()
            if self.watchdog is not None:
                self.watchdog.stop()
            self._lights(False)
        return 0

    def handle(self, cmd: Command) -> ScanOutcome | None:
        """One operator command outside a scan; refusals are shown on the panel."""
        try:
            if cmd.name == "start":
                return self.scan(cmd.arg or "")
            if cmd.name == "estop":
                self.stop_key_at = time.monotonic()
                self.machine.fire("emergency_stop", "e-stop pressed")
                self.ui.show_fault("e-stop pressed", estop=True)
            elif cmd.name == "ack":
                return self.acknowledge()
            elif cmd.name == "resume":
                folder = self._interrupted_named(cmd.arg)
                return self.resume(folder)
            elif cmd.name == "close":
                folder = self._interrupted_named(cmd.arg)
                close_incomplete(folder, "closed by the operator")
                self._register(folder)
                self._offer_or_apply(find_interrupted(self.data_dir))
            elif cmd.name == "stop":
                self.ui.flash("no scan running")
            else:
                self.ui.flash(f"unknown command {cmd.name}")
        except (CommandRefused, ValueError) as e:
            log.info("refused %s: %s", cmd.name, e)
            self.ui.flash(str(e))
        except ScanWriteError as e:  # e.g. the disk is full before the first image
            self._fault(str(e))
        except HardwareError as e:  # e.g. homing after an acknowledge
            self._fault(str(e))
        return None

    def _interrupted_named(self, name: str | None) -> ScanFolder:
        for f in find_interrupted(self.data_dir):
            if name is None or f.path.name == name:
                return f
        raise ValueError(f"no unfinished scan {name or ''}".strip())

    def acknowledge(self) -> ScanOutcome | None:
        """Leave fault / e-stop (explicitly), re-home, then offer unfinished scans."""
        self.machine.fire("acknowledge", "acknowledged by the operator")
        self.last_fault = ""
        try:
            if not self._opened:
                self._open_devices()
            self._home("after acknowledge")
        except HardwareError as e:
            self._fault(f"homing failed: {e}")
            return None
        return self._offer_or_apply(find_interrupted(self.data_dir))

    def _fault(self, message: str, estop: bool = False) -> None:
        self.last_fault = message
        log.error("fault: %s", message)
        if self.current is not None:
            try:
                self.current.append_event({"event": "estop" if estop else "fault", "message": message,
                                           "view": self.current_view})
            except (ScanWriteError, ScanFolderError):
                pass
        if not (estop and self.machine.state == "estop"):
            self.machine.fire("emergency_stop" if estop else "fail", message)
        self.ui.show_fault(message, estop=estop)
        self._update_status()

    # --- scanning -------------------------------------------------------------------
    def scan(self, plant_id: str, views: int | None = None) -> ScanOutcome:
        """Start a new scan of `plant_id` (blocking until it ends one way or another)."""
        if not self.machine.allowed("start_scan"):
            raise CommandRefused("start_scan", self.machine.state)
        n = int(views or self.views)
        cal, files = self._calibration()
        for hook in self.devices.scan_files:
            files.update(hook())
        folder = ScanFolder.create(self.data_dir, plant_id, self.profile, self.station, cal,
                                   started_at=time.time(), views=n, cameras=list(self.devices.cameras),
                                   files=files)
        for w in cal.get("warnings", []):
            folder.append_event({"event": "warning", "message": w})
        self._register(folder)
        log.info("scan %s started (%d views)", folder.path.name, n)
        return self._scan_loop(folder, 0, "new scan")

    def resume(self, folder: ScanFolder) -> ScanOutcome:
        """Continue an interrupted scan from its first missing view (the table is homed)."""
        rep = begin_resume(folder, "resumed by the daemon")
        if rep.first_missing_view is None:
            self.machine.fire("start_scan", f"resume {folder.path.name}: nothing missing")
            return self._hand_over(folder, folder.status()["views"])
        log.info("resuming %s from view %d", folder.path.name, rep.first_missing_view)
        return self._scan_loop(folder, rep.first_missing_view, f"resume from view {rep.first_missing_view}")

    def _calibration(self) -> tuple[dict, dict[str, bytes]]:
        """Which calibration each camera uses, warnings (none / too old), and the copies of
        those versions for the scan folder (station.scan.folder.calibration_record)."""
        from station.scan.folder import calibration_record

        doc, files = calibration_record(self.data_dir, [c.name for c in self.station.cameras],
                                        self.profile.calibration_max_age_days, self.calibration_now())
        for w in doc["warnings"]:
            log.warning("calibration: %s", w)
        return doc, files

    def _register(self, folder: ScanFolder) -> None:
        try:
            self.registry.register_scan(folder)
        except Exception as e:  # noqa: BLE001 - the index must never stop a scan; the folder is the truth
            log.error("registry: cannot register %s: %s", folder.path.name, e)

    def _scan_loop(self, folder: ScanFolder, start_view: int, why: str) -> ScanOutcome:
        doc = folder.status()
        views, step = int(doc["views"]), float(doc["step_deg"])
        self.current, self.current_view = folder, start_view
        self.machine.fire("start_scan", f"{folder.path.name}: {why}")
        plant = doc["plant_id"]
        warn = self._calibration_warnings(folder)
        self.ui.note = f"WARN {warn[0]}" if warn else ""
        try:
            set_motion = getattr(self.devices.turntable, "set_motion", None)
            if set_motion is not None:
                set_motion(self.profile.scan.speed_dps, self.profile.scan.accel_dps2)
            self._shape_moves(folder, None)
            self._lights(True)
            # only images whose bytes match their manifest line are kept (recovery set the others aside)
            have = folder.captured()
            for view in range(start_view, views):
                self.current_view = view
                done = frozenset(c for c, v in have if v == view)
                if done >= set(self.devices.cameras):
                    continue  # captured before an interruption: never redone
                self.ui.show_scanning(plant, view + 1, views, "rotating")
                self._progress(view, views, "rotating")
                self.machine.fire("rotate", f"view {view + 1}/{views}")
                encoder = self._move_to(view * step)
                self.machine.fire("settle", f"view {view + 1}/{views} arrived at {encoder:.2f} deg")
                self.ui.show_scanning(plant, view + 1, views, "settling")
                res = self.capturer.settle(should_abort=self._abort_requested)
                self._shape_moves(folder, view, res)
                if res.warning == "aborted":
                    self._check_operator(moving=False)
                if res.warning:
                    folder.append_event({"event": "warning", "view": view, "message": res.warning})
                    self.ui.show_scanning(plant, view + 1, views, "settle", "WARN")
                self.machine.fire("capture", f"view {view + 1}/{views} settled in {res.settle_time_s:.2f} s")
                self.capturer.capture(folder, view, view * step, encoder, res, skip=done)
                self._progress(view + 1, views, "captured")
                self._tick()
                if self._terminate.is_set() and view + 1 < views:
                    raise ScanInterrupted("shutdown", f"shutdown requested after view {view + 1}/{views}")
            return self._hand_over(folder, views)
        except ScanInterrupted as e:
            return self._interrupted(folder, e)
        except ScanWriteError as e:
            return self._write_failed(folder, e)
        except HardwareError as e:
            self._fault(str(e))
            return self._ended(ScanOutcome(folder, "interrupted", str(e), views_done=self.current_view))

    def _write_failed(self, folder: ScanFolder, e: ScanWriteError) -> ScanOutcome:
        """A scan file could not be written (disk full, I/O error): the scan ends "failed"
        (docs/scan-format.md), what was written stays valid. The folder's state is made
        durable before the operator is told: whoever reads the panel's FAULT finds the
        scan already closed (the reserve released by the failing write leaves room)."""
        full = e.errno in (errno.ENOSPC, errno.EDQUOT)
        reason = "disk full" if full else "write failed"
        try:
            folder.set_status("failed", message=str(e), reason=reason)
        except (ScanWriteError, ScanFolderError) as e2:
            log.error("cannot mark %s failed: %s", folder.path.name, e2)
        self._fault(f"{reason}: scan failed: {e}")
        self._register(folder)
        return self._ended(ScanOutcome(folder, "failed", str(e), views_done=self.current_view))

    def _shape_moves(self, folder: ScanFolder, view: int | None, res=None) -> None:
        """Input shaping (profile scan.shaper): at a scan's start (view None) forget the last
        seedling and go back to plain moves; once this one's sway is identified (the
        predictive settle of its first step), shape every later move for it."""
        set_shaper = getattr(self.devices.turntable, "set_shaper", None)
        if view is None:
            self.capturer.reset_sway()
            if set_shaper is not None and self.profile.scan.shaper != "none":
                set_shaper(None)
            return
        sway = self.capturer.sway
        if res is None or sway is None or self.capturer.identification is not res:
            return
        impulses = self.capturer.new_shaper() if set_shaper is not None else None
        if set_shaper is not None and self.profile.scan.shaper != "none":
            set_shaper(impulses)  # None: this seedling needs no shaping (or no longer)
        folder.append_event({"event": "sway_identified", "view": view, "sway_freq_hz": round(sway.freq_hz, 4),
                             "sway_damping": round(sway.damping_ratio, 4), "shaper": self.profile.scan.shaper,
                             "impulses": [[round(t, 5), round(a, 5)] for t, a in impulses] if impulses else None})

    def _calibration_warnings(self, folder: ScanFolder) -> list[str]:
        cal = folder.status().get("calibration") or {}
        return [str(w) for w in cal.get("warnings", [])] if isinstance(cal, dict) else []

    def _progress(self, done: int, views: int, phase: str) -> None:
        self._update_status()
        if self.on_progress is not None:
            self.on_progress(done, views, phase)

    def _abort_requested(self) -> bool:
        """Settle-loop hook (every frame pair): the loop is alive; peek for stop / e-stop."""
        self._tick()
        cmds = self._commands()
        stop = [c for c in cmds if c.name in ("stop", "estop")]
        for c in cmds:
            if c not in stop:
                self.ui.flash("scan running")
        for c in stop:
            self._requests.put(c)
        return bool(stop)

    def _move_to(self, target_deg: float) -> float:
        """Step to an absolute angle, watching the panel between status polls."""
        tt = self.devices.turntable
        delta = target_deg - self._commanded_deg
        t0 = self.clock.now()
        if abs(delta) < 1e-9:
            return float(tt.status().position_deg)
        target = tt.start_move_by(delta)
        self._commanded_deg = target_deg
        try:
            while True:
                self._check_operator(moving=True)
                st = tt.status()
                if st.fault or st.stalled:
                    raise TurntableFault(f"turntable: {'stalled' if st.stalled else 'fault'} during the move "
                                         f"to {target_deg:.2f} deg (fault code {st.fault_code}, "
                                         f"at {st.position_deg:.2f} deg)")
                if not st.moving:
                    break
                if self.clock.now() - t0 > self.move_timeout_s:
                    raise TurntableFault(f"turntable: move to {target_deg:.2f} deg not finished after "
                                         f"{self.move_timeout_s:g} s (at {st.position_deg:.2f} deg)")
                self._tick()
                self.clock.sleep(self.poll_s)
            encoder = tt.wait_arrived(target)
        finally:
            self.timings["rotate"] += self.clock.now() - t0
        return float(encoder)

    def _wait_at_rest(self) -> None:
        """After a stop: poll until the table has decelerated to rest (e-stop still works)."""
        t0 = self.clock.now()
        while self.devices.turntable.status().moving and self.clock.now() - t0 < self.move_timeout_s:
            for cmd in self._commands():
                if cmd.name == "estop":
                    self.stop_key_at = time.monotonic()
                    self.devices.turntable.estop()
                    raise ScanInterrupted("estop", "e-stop pressed")
            self.clock.sleep(self.poll_s)

    def _interrupted(self, folder: ScanFolder, e: ScanInterrupted) -> ScanOutcome:
        if e.kind == "estop":
            self._fault(str(e), estop=True)
            return self._ended(ScanOutcome(folder, "interrupted", str(e), views_done=self.current_view))
        if e.kind == "shutdown":
            folder.append_event({"event": "checkpoint", "message": str(e), "next_view": self.current_view + 1})
            self._lights(False)
            self.machine.fire("stop_scan", str(e))
            return self._ended(ScanOutcome(folder, "interrupted", str(e), views_done=self.current_view + 1))
        self._lights(False)
        folder.append_event({"event": "stopped", "message": str(e), "view": self.current_view})
        folder.set_status("incomplete", message=str(e), reason="stopped")
        self._register(folder)
        self.machine.fire("stop_scan", str(e))
        self.ui.show_result("Scan stopped", f"{folder.status()['plant_id']} at view {self.current_view + 1}",
                            "marked incomplete")
        return self._ended(ScanOutcome(folder, "incomplete", str(e), views_done=self.current_view))

    def _hand_over(self, folder: ScanFolder, views: int) -> ScanOutcome:
        self.machine.fire("hand_over", f"{folder.path.name}: all {views} views captured")
        self._lights(False)
        missing = folder.missing()  # complete means every image matches its hash
        status = "complete" if not missing else "incomplete"
        folder.set_status(status, message=None if not missing else f"{len(missing)} images missing")
        self._register(folder)
        job_id = None
        if self.queue_jobs and status == "complete":
            job_id = self.job_queue.enqueue(folder.path)
        self.machine.fire("handed_over", f"{folder.path.name} {status}" + (f", job {job_id}" if job_id else ""))
        plant = folder.status()["plant_id"]
        self.ui.show_result("Scan complete" if status == "complete" else "Scan incomplete",
                            f"{plant} {views - len({v for _, v in missing})}/{views} views",
                            f"queued job {job_id}" if job_id else "")
        log.info("scan %s %s%s", folder.path.name, status, f", queued as job {job_id}" if job_id else "")
        return self._ended(ScanOutcome(folder, status, "", job_id, views))

    def _ended(self, outcome: ScanOutcome) -> ScanOutcome:
        self.current = None
        self.last_outcome = outcome
        self._update_status()
        return outcome
