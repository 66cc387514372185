"""One scan run: step, settle, capture every view of a scan folder, and say how it ended.

Why a class of its own: the daemon's service loop (start-up, panel commands, faults,
the registry and queue) and the run of one scan are two jobs; the run needs only its
devices (station.hardware.devices.Devices), a Capturer, the state machine, the panel UI,
a clock and a few hooks into the station around it (`ScanHost`), so tests drive it with
fake devices and a fake host.

Stop and e-stop must reach the motor at once, ahead of anything queued: a step is
`start_move_by`, then the driver's `wait_arrived` with a hook that reads the operator's
keys between its status polls; the moment a stop or e-stop key is read,
`turntable.stop()` / `estop()` goes on the wire and the hook raises to leave the wait.
The settle wait checks the keys between its frames the same way.
"""

from __future__ import annotations

import errno
import logging
import time
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from station.capture import Capturer
from station.clock import Clock
from station.config import Profile
from station.hardware.devices import Devices
from station.hardware.protocols import HardwareError, TurntableFault
from station.machine import CommandRefused, StationMachine
from station.panel_ui import Command, PanelUI
from station.scan.folder import ScanFolder, ScanFolderError, ScanWriteError

log = logging.getLogger("station.daemon")


class ScanInterrupted(Exception):
    """The scan loop was left early: `kind` is "stop", "estop" or "shutdown"."""

    def __init__(self, kind: str, message: str):
        self.kind = kind
        super().__init__(message)


@dataclass
class ScanOutcome:
    folder: ScanFolder
    status: str  # "complete", "incomplete", "failed", "interrupted"
    message: str
    job_id: int | None = None
    views_done: int = 0


@runtime_checkable
class ScanHost(Protocol):
    """What a scan run needs from the station around it (the daemon implements it)."""

    def commands(self) -> list[Command]:
        """Operator commands since the last call (panel keys, control socket)."""

    def put_back(self, command: Command) -> None:
        """Queue a command again (a stop peeked at inside the settle loop)."""

    def fault(self, message: str, estop: bool = False) -> None:
        """Enter fault / e-stop and show it."""

    def lights(self, on: bool) -> None: ...

    def register(self, folder: ScanFolder) -> None:
        """Index the folder (never raises)."""

    def enqueue(self, folder: ScanFolder) -> int | None:
        """Queue a complete scan for the worker; its job id (None: not queued)."""

    def tick(self) -> None:
        """The loop is alive (watchdog)."""

    def terminating(self) -> bool:
        """SIGTERM asked: checkpoint after this view."""

    def progress(self, done: int, views: int, phase: str) -> None: ...


class ScanRun:
    """Run `folder` from `start_view` to its end; `run()` returns the ScanOutcome."""

    def __init__(self, folder: ScanFolder, start_view: int, *, devices: Devices, capturer: Capturer,
                 machine: StationMachine, ui: PanelUI, clock: Clock, profile: Profile, host: ScanHost,
                 poll_s: float = 0.02, move_timeout_s: float = 30.0, commanded_deg: float = 0.0) -> None:
        self.folder, self.start_view = folder, start_view
        self.devices, self.capturer, self.machine, self.ui = devices, capturer, machine, ui
        self.clock, self.profile, self.host = clock, profile, host
        self.poll_s, self.move_timeout_s = poll_s, move_timeout_s  # the stop ramp's wait
        self.view = start_view
        self.rotate_s = 0.0
        self.stop_key_at: float | None = None  # time.monotonic() when a stop/e-stop key was read
        self.commanded_deg = commanded_deg  # where the table was sent last (0 after homing)
        # how it ended, set before the last state change, so a status read at "idle" has it
        self.outcome: ScanOutcome | None = None

    # --- the run --------------------------------------------------------------------
    def run(self, why: str) -> ScanOutcome:
        folder = self.folder
        doc = folder.status()
        views, step = int(doc["views"]), float(doc["step_deg"])
        self.machine.fire("start_scan", f"{folder.path.name}: {why}")
        plant = doc["plant_id"]
        cal = doc.get("calibration") or {}
        warn = [str(w) for w in cal.get("warnings", [])] if isinstance(cal, dict) else []
        self.ui.note = f"WARN {warn[0]}" if warn else ""
        tt = self.devices.turntable
        try:
            tt.set_motion(self.profile.scan.speed_dps, self.profile.scan.accel_dps2)
            self._shape_moves(None)
            self.host.lights(True)
            # only images whose bytes match their manifest line are kept (recovery set the others aside)
            have = folder.captured()
            for view in range(self.start_view, views):
                self.view = view
                done = frozenset(c for c, v in have if v == view)
                if done >= set(self.devices.cameras):
                    continue  # captured before an interruption: never redone
                self.ui.show_scanning(plant, view + 1, views, "rotating")
                self.host.progress(view, views, "rotating")
                self.machine.fire("rotate", f"view {view + 1}/{views}")
                encoder = self._move_to(view * step)
                self.machine.fire("settle", f"view {view + 1}/{views} arrived at {encoder:.2f} deg")
                self.ui.show_scanning(plant, view + 1, views, "settling")
                res = self.capturer.settle(should_abort=self._abort_requested)
                self._shape_moves(view, res)
                if res.warning == "aborted":
                    self._check_operator(moving=False)
                if res.warning:
                    folder.append_event({"event": "warning", "view": view, "message": res.warning})
                    self.ui.show_scanning(plant, view + 1, views, "settle", "WARN")
                self.machine.fire("capture", f"view {view + 1}/{views} settled in {res.settle_time_s:.2f} s")
                self.capturer.capture(folder, view, view * step, encoder, res, skip=done)
                self.host.progress(view + 1, views, "captured")
                self.host.tick()
                if self.host.terminating() and view + 1 < views:
                    raise ScanInterrupted("shutdown", f"shutdown requested after view {view + 1}/{views}")
            return self.hand_over(views)
        except ScanInterrupted as e:
            return self._interrupted(e)
        except ScanWriteError as e:
            return self._write_failed(e)
        except HardwareError as e:
            self.host.fault(e.for_operator())
            return ScanOutcome(folder, "interrupted", str(e), views_done=self.view)

    def hand_over(self, views: int) -> ScanOutcome:
        """All views captured: close the folder (complete if every image checks out), queue it."""
        folder = self.folder
        self.machine.fire("hand_over", f"{folder.path.name}: all {views} views captured")
        self.host.lights(False)
        missing = folder.missing()  # complete means every image matches its hash
        status = "complete" if not missing else "incomplete"
        folder.set_status(status, message=None if not missing else f"{len(missing)} images missing")
        self.host.register(folder)
        job_id = self.host.enqueue(folder) if status == "complete" else None
        self.outcome = ScanOutcome(folder, status, "", job_id, views)  # known before the station is idle
        self.machine.fire("handed_over", f"{folder.path.name} {status}" + (f", job {job_id}" if job_id else ""))
        plant = folder.status()["plant_id"]
        self.ui.show_result("Scan complete" if status == "complete" else "Scan incomplete",
                            f"{plant} {views - len({v for _, v in missing})}/{views} views",
                            f"queued job {job_id}" if job_id else "")
        log.info("scan %s %s%s", folder.path.name, status, f", queued as job {job_id}" if job_id else "")
        return self.outcome

    # --- motion ---------------------------------------------------------------------
    def _move_to(self, target_deg: float) -> float:
        """Step to an absolute angle; the driver's wait reads the operator between polls."""
        tt = self.devices.turntable
        delta = target_deg - self.commanded_deg
        t0 = self.clock.now()
        if abs(delta) < 1e-9:
            return float(tt.status().position_deg)
        try:
            self._check_operator(moving=False)
            target = tt.start_move_by(delta)
            self.commanded_deg = target_deg

            def between_polls() -> None:
                self._check_operator(moving=True)
                self.host.tick()

            try:
                return float(tt.wait_arrived(target, on_poll=between_polls))
            except TurntableFault as e:
                raise TurntableFault(str(e), summary=self._what_happened(target_deg)) from e
        finally:
            self.rotate_s += self.clock.now() - t0

    def _what_happened(self, target_deg: float) -> str:
        """The operator's first words for a failed move (the panel shows the start of the
        message; the driver's detail follows for the log and the scan's events)."""
        try:
            st = self.devices.turntable.status()
        except HardwareError:
            return f"turntable: no answer after the move to {target_deg:.2f} deg"
        if st.stalled:
            what = "stalled"
        elif st.fault:
            what = f"fault {st.fault_code}"
        else:
            what = "did not arrive"
        return f"turntable: {what} during the move to {target_deg:.2f} deg (at {st.position_deg:.2f} deg)"

    def _shape_moves(self, view: int | None, res=None) -> None:
        """Input shaping (profile scan.shaper): at a scan's start (view None) forget the last
        seedling and go back to plain moves; once this one's sway is identified (the
        predictive settle of its first step), shape every later move for it."""
        tt = self.devices.turntable
        shaping = self.profile.scan.shaper != "none"
        if view is None:
            self.capturer.reset_sway()
            if shaping:
                tt.set_shaper(None)
            return
        sway = self.capturer.sway
        if res is None or sway is None or self.capturer.identification is not res:
            return
        impulses = self.capturer.new_shaper()
        if shaping:
            tt.set_shaper(impulses)  # None: this seedling needs no shaping (or no longer)
        self.folder.append_event({"event": "sway_identified", "view": view, "sway_freq_hz": round(sway.freq_hz, 4),
                                  "sway_damping": round(sway.damping_ratio, 4), "shaper": self.profile.scan.shaper,
                                  "impulses": [[round(t, 5), round(a, 5)] for t, a in impulses] if impulses
                                  else None})

    # --- the operator ---------------------------------------------------------------
    def _check_operator(self, moving: bool) -> None:
        """During a scan: act on stop / e-stop at once (on the wire now), refuse the rest."""
        for cmd in self.host.commands():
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

    def _abort_requested(self) -> bool:
        """Settle-loop hook (every frame pair): the loop is alive; peek for stop / e-stop."""
        self.host.tick()
        cmds = self.host.commands()
        stop = [c for c in cmds if c.name in ("stop", "estop")]
        for c in cmds:
            if c not in stop:
                self.ui.flash("scan running")
        for c in stop:
            self.host.put_back(c)
        return bool(stop)

    def _wait_at_rest(self) -> None:
        """After a stop: poll until the table has decelerated to rest (e-stop still works)."""
        tt = self.devices.turntable
        t0 = self.clock.now()
        while tt.status().moving and self.clock.now() - t0 < self.move_timeout_s:
            for cmd in self.host.commands():
                if cmd.name == "estop":
                    self.stop_key_at = time.monotonic()
                    tt.estop()
                    raise ScanInterrupted("estop", "e-stop pressed")
            self.clock.sleep(self.poll_s)

    # --- endings --------------------------------------------------------------------
    def _interrupted(self, e: ScanInterrupted) -> ScanOutcome:
        folder = self.folder
        if e.kind == "estop":
            self.host.fault(str(e), estop=True)
            return ScanOutcome(folder, "interrupted", str(e), views_done=self.view)
        if e.kind == "shutdown":
            folder.append_event({"event": "checkpoint", "message": str(e), "next_view": self.view + 1})
            self.host.lights(False)
            self.outcome = ScanOutcome(folder, "interrupted", str(e), views_done=self.view + 1)
            self.machine.fire("stop_scan", str(e))
            return self.outcome
        self.host.lights(False)
        folder.append_event({"event": "stopped", "message": str(e), "view": self.view})
        folder.set_status("incomplete", message=str(e), reason="stopped")
        self.host.register(folder)
        self.outcome = ScanOutcome(folder, "incomplete", str(e), views_done=self.view)
        self.machine.fire("stop_scan", str(e))
        self.ui.show_result("Scan stopped", f"{folder.status()['plant_id']} at view {self.view + 1}",
                            "marked incomplete")
        return self.outcome

    def _write_failed(self, e: ScanWriteError) -> ScanOutcome:
        """A scan file could not be written (disk full, I/O error): the scan ends "failed"
        (docs/scan-format.md), what was written stays valid. The folder's state is made
        durable before the operator is told: whoever reads the panel's FAULT finds the
        scan already closed (the reserve released by the failing write leaves room)."""
        folder = self.folder
        full = e.errno in (errno.ENOSPC, errno.EDQUOT)
        reason = "disk full" if full else "write failed"
        try:
            folder.set_status("failed", message=str(e), reason=reason)
        except (ScanWriteError, ScanFolderError) as e2:
            log.error("cannot mark %s failed: %s", folder.path.name, e2)
        self.host.fault(f"{reason}: scan failed: {e}")
        self.host.register(folder)
        return ScanOutcome(folder, "failed", str(e), views_done=self.view)
