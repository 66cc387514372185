"""The scan daemon: owns the hardware, runs the state machine, the service loop and the panel.

The run of one scan (step, settle, capture, how it ended) is station/scan_run.py's
`ScanRun`; the daemon creates or resumes the folder, hands the run its devices and
itself as the `ScanHost` (operator commands, faults, lights, registry, queue), and
keeps the outcome.

What the daemon never does: reconstruct. A finished scan is registered and queued
(SQLite); `station worker` does the rest. A scan that is interrupted (fault, e-stop,
crash, SIGTERM) keeps status "scanning" so that start-up (or the operator after
acknowledging) finds it and resumes from the first missing view after re-homing, or
closes it as incomplete. An operator's stop closes it as incomplete; a file that cannot
be written (disk full) ends it as failed.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from pathlib import Path
from typing import Callable

from station.calibration.check import calibration_for_scan
from station.capture import Capturer
from station.clock import Clock
from station.config import Profile, StationConfig
from station.hardware.devices import Devices
from station.hardware.protocols import HardwareError
from station.machine import CommandRefused, StationMachine
from station.panel_ui import Command, PanelUI
from station.scan.folder import ScanFolder, ScanFolderError, ScanWriteError, find_interrupted
from station.scan.resume import begin_resume, cleanup_staging, close_incomplete
from station.scan_run import ScanInterrupted, ScanOutcome, ScanRun

__all__ = ["Daemon", "Devices", "ScanInterrupted", "ScanOutcome"]  # Devices, Scan*: their old home

log = logging.getLogger("station.daemon")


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
        self._run: ScanRun | None = None  # the scan being run, if any
        self.last_outcome: ScanOutcome | None = None
        self.last_fault = ""
        self._stop_key_at: float | None = None  # time.monotonic() when a stop/e-stop key was read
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
        run = self._run
        last = run.outcome if run is not None and run.outcome is not None else self.last_outcome
        st = {"state": self.machine.state, "phase": self.machine.phase, "reason": self.machine.reason,
              "station": self.station.name, "profile": self.profile.name,
              "scan": folder.path.name if folder is not None else None,
              "view": self.current_view, "views": self.views, "fault": self.last_fault or None,
              "last_scan": (last.folder.path.name if last else None),
              "last_status": (last.status if last else None)}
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
            self._fault(f"start-up: {e.for_operator()}")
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
        self.devices.turntable.clear_fault()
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
                self.register(f)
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
                self.clock.sleep(self.idle_poll_s)  # a VirtualClock's real_pause_s lets simulators run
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
                self._stop_key_at = time.monotonic()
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
                self.register(folder)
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
            self._fault(e.for_operator())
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
            self._fault(f"homing failed: {e.for_operator()}")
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
        cal, files = calibration_for_scan(self.data_dir, [c.name for c in self.station.cameras],
                                          self.profile.calibration_max_age_days, self.calibration_now())
        for hook in self.devices.scan_files:
            files.update(hook())
        folder = ScanFolder.create(self.data_dir, plant_id, self.profile, self.station, cal,
                                   started_at=time.time(), views=n, cameras=list(self.devices.cameras),
                                   files=files)
        for w in cal.get("warnings", []):
            folder.append_event({"event": "warning", "message": w})
        self.register(folder)
        log.info("scan %s started (%d views)", folder.path.name, n)
        return self._run_scan(folder, 0, "new scan")

    def resume(self, folder: ScanFolder) -> ScanOutcome:
        """Continue an interrupted scan from its first missing view (the table is homed)."""
        rep = begin_resume(folder, "resumed by the daemon")
        if rep.first_missing_view is None:
            self.machine.fire("start_scan", f"resume {folder.path.name}: nothing missing")
            run = self._new_run(folder, 0)
            return self._ended(run, run.hand_over(folder.status()["views"]))
        log.info("resuming %s from view %d", folder.path.name, rep.first_missing_view)
        return self._run_scan(folder, rep.first_missing_view, f"resume from view {rep.first_missing_view}")

    def _new_run(self, folder: ScanFolder, start_view: int) -> ScanRun:
        run = ScanRun(folder, start_view, devices=self.devices, capturer=self.capturer, machine=self.machine,
                      ui=self.ui, clock=self.clock, profile=self.profile, host=self, poll_s=self.poll_s,
                      move_timeout_s=self.move_timeout_s, commanded_deg=self._commanded_deg)
        self.current, self._run = folder, run
        return run

    def _run_scan(self, folder: ScanFolder, start_view: int, why: str) -> ScanOutcome:
        run = self._new_run(folder, start_view)
        return self._ended(run, run.run(why))

    def _ended(self, run: ScanRun, outcome: ScanOutcome) -> ScanOutcome:
        self.timings["rotate"] += run.rotate_s
        self._commanded_deg = run.commanded_deg
        if run.stop_key_at is not None:
            self._stop_key_at = run.stop_key_at
        self.current, self._run = None, None
        self.last_outcome = outcome
        self._update_status()
        return outcome

    @property
    def current_view(self) -> int:
        return self._run.view if self._run is not None else 0

    @property
    def stop_key_at(self) -> float | None:
        """time.monotonic() when the last stop / e-stop key was read (in a scan or not)."""
        run = self._run
        return run.stop_key_at if run is not None and run.stop_key_at is not None else self._stop_key_at

    # --- ScanHost: what a scan run asks of the station ---------------------------------
    def commands(self) -> list[Command]:
        return self._commands()

    def put_back(self, command: Command) -> None:
        self._requests.put(command)

    def fault(self, message: str, estop: bool = False) -> None:
        self._fault(message, estop=estop)

    def lights(self, on: bool) -> None:
        self._lights(on)

    def register(self, folder: ScanFolder) -> None:
        try:
            self.registry.register_scan(folder)
        except Exception as e:  # noqa: BLE001 - the index must never stop a scan; the folder is the truth
            log.error("registry: cannot register %s: %s", folder.path.name, e)

    def enqueue(self, folder: ScanFolder) -> int | None:
        return self.job_queue.enqueue(folder.path) if self.queue_jobs else None

    def tick(self) -> None:
        self._tick()

    def terminating(self) -> bool:
        return self._terminate.is_set()

    def progress(self, done: int, views: int, phase: str) -> None:
        self._update_status()
        if self.on_progress is not None:
            self.on_progress(done, views, phase)
