"""The operator's screens on the front panel (keypad + character LCD).

The UI turns keys into commands for the daemon (`Command("start", "00123")`) and the
daemon's state into screens; it decides nothing itself, so every command still goes
through the state machine, and a refused one comes back as a one-line message. E-stop
and stop are recognised on every screen. The key flow is documented in
docs/front-panel-operation.md.
"""

from __future__ import annotations

import textwrap
from dataclasses import dataclass

from station.hardware.protocols import FrontPanel, KeyEvent

MAX_ID_LEN = 16


@dataclass(frozen=True)
class Command:
    name: str  # "start", "stop", "estop", "ack", "resume", "close"
    arg: str | None = None


class PanelUI:
    """Screens: idle (plant-ID entry), scanning (progress), result, fault, estop, resume offer."""

    def __init__(self, panel: FrontPanel | None, width: int = 20, lines: int = 4, id_prefix: str = "P") -> None:
        self.panel = panel
        self.id_prefix = id_prefix  # the keypad has digits only; labels read "P00123"
        self.width = width
        self.lines = lines
        self.screen = "boot"
        self.plant_id = ""
        self.note = ""  # one-line message (a refused command, a hint)
        self._shown: list[str] | None = None
        self._led: str | None = None
        self._ctx: dict = {}
        self.last_result = ""  # the last scan's grade or "not graded: <why>" (the registry's)
        self._result_polled = float("-inf")

    # --- keys -> commands -------------------------------------------------------------
    def handle(self, keys: list[KeyEvent]) -> list[Command]:
        out: list[Command] = []
        for ev in keys:
            cmd = self._key(ev.key)
            if cmd is not None:
                out.append(cmd)
        if keys:
            self._redraw()
        return out

    def _key(self, key: str) -> Command | None:
        if key == "estop":
            return Command("estop")
        if key == "stop":
            return Command("stop")
        s = self.screen
        if key == "start" and s in ("scanning", "fault", "estop", "resume", "boot"):
            return Command("start")  # the state machine refuses it, and the panel says why
        if s in ("fault", "estop"):
            return Command("ack") if key == "ok" else None
        if s == "resume":
            if key == "ok":
                return Command("resume", self._ctx.get("scan"))
            if key == "back":
                return Command("close", self._ctx.get("scan"))
            return None
        if s == "result":
            self.show_idle()
            if not key.isdigit():
                return None
            s = "idle"
        if s == "idle":
            if key.isdigit():
                if len(self.plant_id) < MAX_ID_LEN:
                    self.plant_id += key
                self.note = ""
            elif key == "back":
                self.plant_id = self.plant_id[:-1]
            elif key in ("start", "ok"):
                if not self.plant_id:
                    self.note = "enter plant ID first"
                    return None
                return Command("start", self.id_prefix + self.plant_id)
        return None

    # --- screens ----------------------------------------------------------------------
    def show_idle(self, note: str = "") -> None:
        self.screen, self._ctx = "idle", {}
        self.note = note
        self._redraw()

    def show_booting(self, text: str) -> None:
        self.screen, self._ctx = "boot", {"text": text}
        self.note = ""
        self._redraw()

    def show_scanning(self, plant_id: str, view: int, views: int, phase: str, detail: str = "") -> None:
        self.screen = "scanning"
        self._ctx = {"plant": plant_id, "view": view, "views": views, "phase": phase, "detail": detail}
        self._redraw()

    def show_result(self, title: str, detail: str, detail2: str = "") -> None:
        self.screen, self._ctx = "result", {"title": title, "detail": detail, "detail2": detail2}
        self.plant_id = ""
        self.note = ""
        self._redraw()

    def show_fault(self, message: str, estop: bool = False) -> None:
        self.screen = "estop" if estop else "fault"
        self._ctx = {"message": message}
        self.note = ""
        self._redraw()

    def show_resume(self, scan_name: str, plant_id: str, next_view: int, views: int) -> None:
        self.screen = "resume"
        self._ctx = {"scan": scan_name, "plant": plant_id, "view": next_view, "views": views}
        self.note = ""
        self._redraw()

    def poll_last_result(self, registry, now: float, every_s: float = 2.0) -> None:
        """On the Ready screen, show the last scan's result as the worker recorded it in the
        registry (its traits stage, or its failure): polled every few seconds, never raises.
        `registry` is a function giving the Registry (opening it may fail too)."""
        if self.screen != "idle" or now - self._result_polled < every_s:
            return
        self._result_polled = now
        try:
            last = registry().last_result()
        except Exception:  # noqa: BLE001 - the panel must not fail over the index
            return
        text = f"Last {last['plant_id']}: {last['text']}" if last else ""
        if text != self.last_result:
            self.last_result = text
            self._redraw()

    def flash(self, note: str) -> None:
        """A one-line message under the current screen (e.g. a refused command)."""
        self.note = note
        self._redraw()

    def render(self) -> list[str]:
        c, w = self._ctx, self.width
        s = self.screen
        if s == "boot":
            body = ["station", c.get("text", "")]
            led = "amber"
        elif s == "idle":
            body = ["Ready", f"Plant ID: {self.id_prefix}{self.plant_id}_"]
            body += textwrap.wrap(self.last_result, w)[:2] if self.last_result else ["START=scan BACK=del"]
            led = "green"
        elif s == "scanning":
            body = [f"Scan {c['plant']}", f"view {c['view']}/{c['views']}",
                    f"{c['phase']} {c['detail']}".strip(), "STOP=stop"]
            led = "amber"
        elif s == "result":
            body = [c["title"], c["detail"], c["detail2"], "OK=next"]
            led = "green"
        elif s in ("fault", "estop"):
            head = "E-STOP" if s == "estop" else "FAULT"
            msg = textwrap.wrap(c["message"], w)[: max(self.lines - 2, 1)]
            body = [head, *msg, "OK=acknowledge"]
            led = "blink-red" if s == "estop" else "red"
        elif s == "resume":
            body = ["Unfinished scan", f"{c['plant']} view {c['view']}/{c['views']}", "OK=resume", "BACK=close"]
            led = "amber"
        else:
            body, led = [s], "off"
        if self.note:
            note = textwrap.wrap(self.note, w)[: 2 if self.lines >= 4 else 1]
            body = body[: self.lines - len(note)] + note
        self._led_state = led
        return [line[:w] for line in body[: self.lines]]

    def _redraw(self) -> None:
        lines = self.render()
        if self.panel is None:
            return
        if lines != self._shown:
            self.panel.show(lines)
            self._shown = lines
        if self._led_state != self._led:
            self.panel.set_led(self._led_state)
            self._led = self._led_state
