"""The simulated panel's operator, from outside the process: press keys, read the LCD.

Why: an integrator who writes a panel client from docs/front-panel.md plays the
station's side of the link; to exercise the key / ACK path (sequence numbers, repeats,
de-duplication) someone must press the simulated panel's keys. `station sim` serves
this small line protocol on a TCP port next to the devices (127.0.0.1 by default):

    press KEY        -> {"ok": true, "seq": 3}
    type DIGITS      -> {"ok": true, "seqs": [4, 5]}
    lcd              -> {"ok": true, "lines": ["...", ...], "led": "green"}
    keys             -> {"ok": true, "acked": [0, 1], "pending": [2]}
    ignore-acks on|off, mute on|off  (the panel's fault switches)
    reboot           -> {"ok": true}
    stats            -> {"ok": true, "stats": {...}}

One command per line, one JSON line back; a bad command gets {"ok": false, "error": ...}.
`station sim panel URL COMMAND...` is a client for it (docs/front-panel.md).
"""

from __future__ import annotations

import json
import logging
import socket
import threading

from firmware_sim.panel import SimulatedPanel

log = logging.getLogger(__name__)

MAX_LINE = 256


class PanelControlServer:
    def __init__(self, panel: SimulatedPanel, host: str = "127.0.0.1", port: int = 0) -> None:
        self.panel = panel
        self._server = socket.create_server((host, port))
        self._server.settimeout(0.2)
        self.host, self.port = self._server.getsockname()[:2]
        self.url = f"tcp://{self.host}:{self.port}"
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="sim-panel-control", daemon=True)

    def start(self) -> PanelControlServer:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._server.close()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._server.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            threading.Thread(target=self._client, args=(conn,), daemon=True).start()

    def _client(self, conn: socket.socket) -> None:
        with conn:
            conn.settimeout(30.0)
            f = conn.makefile("rwb")
            try:
                while not self._stop.is_set():
                    line = f.readline(MAX_LINE)
                    if not line:
                        return
                    f.write((json.dumps(self.execute(line.decode("ascii", "replace"))) + "\n").encode())
                    f.flush()
            except OSError as e:
                log.debug("panel control client gone: %s", e)

    def execute(self, line: str) -> dict:
        """One command line -> its JSON answer (never raises)."""
        words = line.split()
        if not words:
            return {"ok": False, "error": "empty command"}
        cmd, args = words[0].lower(), words[1:]
        p = self.panel
        try:
            if cmd == "press" and len(args) == 1:
                return {"ok": True, "seq": p.press(args[0])}
            if cmd == "type" and len(args) == 1:
                return {"ok": True, "seqs": p.type_digits(args[0])}
            if cmd == "lcd" and not args:
                return {"ok": True, "lines": p.lcd_lines(), "led": p.led}
            if cmd == "keys" and not args:
                return {"ok": True, "acked": p.acked, "pending": p.pending}
            if cmd in ("ignore-acks", "mute") and len(args) == 1 and args[0] in ("on", "off"):
                setattr(p, "sim_ignore_acks" if cmd == "ignore-acks" else "sim_mute", args[0] == "on")
                return {"ok": True}
            if cmd == "reboot" and not args:
                p.reboot()
                return {"ok": True}
            if cmd == "stats" and not args:
                return {"ok": True, "stats": p.stats}
        except ValueError as e:
            return {"ok": False, "error": str(e)}
        return {"ok": False, "error": f"unknown command {line.strip()!r}: press KEY, type DIGITS, lcd, keys, "
                                      f"ignore-acks on|off, mute on|off, reboot, stats"}


def send(url: str, command: str, timeout_s: float = 5.0) -> dict:
    """Send one command to a PanelControlServer at `url` (tcp://HOST:PORT)."""
    if not url.startswith("tcp://"):
        raise ValueError(f"panel control URL must be tcp://HOST:PORT, got {url!r}")
    host, _, port = url[len("tcp://"):].rpartition(":")
    with socket.create_connection((host, int(port)), timeout=timeout_s) as s:
        s.sendall(command.strip().encode("ascii") + b"\n")
        f = s.makefile("rb")
        line = f.readline(65536)
    if not line:
        raise ConnectionError(f"{url}: closed without an answer")
    return json.loads(line)
