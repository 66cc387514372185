"""The daemon's state machine: which commands are allowed when, and what each state means.

One `transitions` HierarchicalMachine. `scanning` has three sub-states (rotating,
settling, capturing) so "a scan is running" is one test (`machine.scanning`) and the
panel can show the phase. Every transition is logged with the old state, the new state
and the reason, and kept in `history`. A trigger that is not allowed in the current
state raises `CommandRefused` with a message for the operator ("cannot start a scan
while fault: acknowledge the fault first"). Entering `fault` or `estop` calls the
`make_safe` callback (motor stopped, lights off) before anything else happens, and only
`acknowledge` leaves them (to `homing`: a table that faulted must find its index again).
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from typing import Callable

from transitions import MachineError
from transitions.extensions import HierarchicalMachine

log = logging.getLogger("station.machine")
logging.getLogger("transitions").setLevel(logging.WARNING)  # our own log says it in words

STATES = [
    "booting",
    "homing",
    "idle",
    {"name": "scanning", "children": ["rotating", "settling", "capturing"]},
    "handing_over",
    "fault",
    "estop",
]

SCAN_STATES = ("scanning_rotating", "scanning_settling", "scanning_capturing")
ANY = "*"

TRANSITIONS = [
    {"trigger": "booted", "source": "booting", "dest": "homing"},
    {"trigger": "home", "source": ["idle"], "dest": "homing"},
    {"trigger": "homed", "source": "homing", "dest": "idle"},
    {"trigger": "start_scan", "source": "idle", "dest": "scanning_rotating"},
    {"trigger": "rotate", "source": list(SCAN_STATES), "dest": "scanning_rotating"},
    {"trigger": "settle", "source": ["scanning_rotating", "scanning_settling"], "dest": "scanning_settling"},
    {"trigger": "capture", "source": ["scanning_settling", "scanning_rotating"], "dest": "scanning_capturing"},
    {"trigger": "hand_over", "source": list(SCAN_STATES), "dest": "handing_over"},
    {"trigger": "handed_over", "source": "handing_over", "dest": "idle"},
    {"trigger": "stop_scan", "source": list(SCAN_STATES), "dest": "idle"},
    {"trigger": "fail", "source": ["booting", "homing", "idle", *SCAN_STATES, "handing_over", "fault"], "dest": "fault"},
    {"trigger": "emergency_stop", "source": ["booting", "homing", "idle", *SCAN_STATES, "handing_over", "fault", "estop"],
     "dest": "estop"},
    {"trigger": "acknowledge", "source": ["fault", "estop"], "dest": "homing"},
]

# Words for a refused command, by trigger: what the operator asked for.
_ASKED = {
    "booted": "finish booting", "home": "home the turntable", "homed": "finish homing",
    "start_scan": "start a scan", "rotate": "rotate", "settle": "settle", "capture": "capture",
    "hand_over": "hand the scan over", "handed_over": "finish the hand-over",
    "stop_scan": "stop the scan", "fail": "enter fault", "emergency_stop": "e-stop",
    "acknowledge": "acknowledge",
}
_HINT = {
    "fault": "acknowledge the fault first (OK on the panel)",
    "estop": "release the e-stop and acknowledge (OK on the panel)",
    "homing": "wait for homing to finish",
    "booting": "wait for start-up to finish",
    "handing_over": "wait for the hand-over to finish",
}


class CommandRefused(Exception):
    """A command that the current state does not allow; the message says why and what to do."""

    def __init__(self, command: str, state: str):
        self.command, self.state = command, state
        hint = _HINT.get(state) or ("a scan is running: stop it first" if state.startswith("scanning") else "")
        msg = f"cannot {_ASKED.get(command, command)} while {state.replace('_', ' ')}"
        super().__init__(msg + (f": {hint}" if hint else ""))


@dataclass(frozen=True)
class TransitionRecord:
    old: str
    new: str
    trigger: str
    reason: str
    time: float


class StationMachine:
    """The station's state; call `fire(trigger, reason)`; read `state`, `scanning`, `history`."""

    def __init__(self, make_safe: Callable[[str], None] | None = None, clock=None,
                 on_change: Callable[[TransitionRecord], None] | None = None) -> None:
        self._make_safe = make_safe
        self._clock = clock
        self._on_change = on_change
        self._lock = threading.RLock()
        self.history: list[TransitionRecord] = []
        self.reason = "starting"
        self._m = HierarchicalMachine(model=self, states=STATES, transitions=TRANSITIONS,
                                      initial="booting", send_event=True, auto_transitions=False,
                                      after_state_change="_record", model_attribute="state")
        self._m.on_enter_fault("_safe")
        self._m.on_enter_estop("_safe")

    # -- transitions callbacks --------------------------------------------------------
    def _safe(self, event) -> None:
        if self._make_safe is not None:
            self._make_safe(self.state)

    def _record(self, event) -> None:
        reason = event.kwargs.get("reason", "")
        t = self._clock.now() if self._clock is not None else 0.0
        rec = TransitionRecord(event.transition.source, event.transition.dest, event.event.name, reason, t)
        self.history.append(rec)
        del self.history[:-200]
        self.reason = reason
        level = logging.WARNING if rec.new in ("fault", "estop") else logging.INFO
        log.log(level, "state %s -> %s (%s): %s", rec.old, rec.new, rec.trigger, reason)
        if self._on_change is not None:
            self._on_change(rec)

    # -- public -----------------------------------------------------------------------
    def fire(self, trigger: str, reason: str) -> None:
        """Run `trigger` (one of TRANSITIONS) or raise CommandRefused."""
        with self._lock:
            if trigger not in _ASKED:
                raise ValueError(f"unknown trigger {trigger!r}")
            try:
                ok = self.trigger(trigger, reason=reason)
            except MachineError:
                ok = False
            if not ok:
                log.info("refused %s in state %s (%s)", trigger, self.state, reason)
                raise CommandRefused(trigger, self.state)

    def allowed(self, trigger: str) -> bool:
        return trigger in self._m.get_triggers(self.state)

    @property
    def scanning(self) -> bool:
        return self.state in SCAN_STATES

    @property
    def phase(self) -> str:
        """The scan phase (rotating / settling / capturing) or the state itself."""
        return self.state.split("_", 1)[1] if self.scanning else self.state
