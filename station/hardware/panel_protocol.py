"""The front-panel line protocol, shared by the station driver and the simulated panel.

One module defines every frame, its encoder and the incremental reader, so both ends
cannot drift apart. The wire format (docs/front-panel.md has the full reference):

    $TYPE[,field...]*HH\\n

ASCII only; HH is the XOR of every byte between '$' and '*' as two hex digits (the
NMEA checksum: trivial to compute on an 8-bit keypad controller, and it catches every
single-byte error). A frame is at most MAX_FRAME bytes including '$' and '\\n'.

The reader never raises: a panel on a noisy cable must not crash the daemon. Every
rejected frame is counted under one reason (REJECT_REASONS) and parsing resumes at the
next '$'.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import ClassVar, Union

PROTOCOL_VERSION = 1
MAX_FRAME = 64
MAX_TEXT = 40
MAX_LINES = 4
START, END, CHECK = ord("$"), ord("\n"), ord("*")
KEYS = ("start", "stop", "up", "down", "ok", "back", "estop",
        "0", "1", "2", "3", "4", "5", "6", "7", "8", "9")
LED_STATES = ("off", "green", "amber", "red", "blink-red")
REJECT_REASONS = ("bad_checksum", "unknown_type", "bad_fields", "truncated", "overlong",
                  "malformed")
TEXT_FORBIDDEN = "$*"


class PanelFrameError(ValueError):
    """A frame could not be parsed or encoded; `reason` is one of REJECT_REASONS."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason


def checksum(body: bytes) -> int:
    """XOR of the bytes between '$' and '*'."""
    value = 0
    for b in body:
        value ^= b
    return value


def is_text_ok(text: str) -> bool:
    return all(0x20 <= ord(c) <= 0x7E and c not in TEXT_FORBIDDEN for c in text)


def sanitize_text(text: str, width: int = MAX_TEXT) -> str:
    """Printable, frame-safe text cut to `width` (anything else becomes '?')."""
    return "".join(c if is_text_ok(c) else "?" for c in str(text))[:width]


# --- frames ---------------------------------------------------------------------------

_UINT = re.compile(r"[0-9]{1,10}\Z")
_FIRMWARE = re.compile(r"[A-Za-z0-9._+-]{1,16}\Z")


def _uint(field: str, name: str, lo: int, hi: int) -> int:
    if not _UINT.match(field):
        raise PanelFrameError("bad_fields", f"{name} must be a decimal number, got {field!r}")
    value = int(field)
    if not lo <= value <= hi:
        raise PanelFrameError("bad_fields", f"{name}={value} is outside {lo}..{hi}")
    return value


def _choice(field: str, name: str, options: tuple[str, ...]) -> str:
    if field not in options:
        raise PanelFrameError("bad_fields", f"{name} {field!r} is not one of {', '.join(options)}")
    return field


@dataclass(frozen=True)
class Key:
    """Panel -> station: a key went down. `seq` (0..255) numbers key frames; the
    panel repeats an un-acknowledged one, the station drops repeats it has seen."""

    seq: int
    key: str
    TYPE: ClassVar[str] = "KEY"

    def fields(self) -> list[str]:
        return [str(self.seq), self.key]

    @classmethod
    def parse(cls, f: list[str]) -> "Key":
        return cls(_uint(f[0], "seq", 0, 255), _choice(f[1], "key", KEYS))


@dataclass(frozen=True)
class Heartbeat:
    """Either direction, every HEARTBEAT_S: 'I am alive', with the sender's uptime."""

    uptime_ms: int
    TYPE: ClassVar[str] = "HB"

    def fields(self) -> list[str]:
        return [str(self.uptime_ms)]

    @classmethod
    def parse(cls, f: list[str]) -> "Heartbeat":
        return cls(_uint(f[0], "uptime_ms", 0, 2**32 - 1))


@dataclass(frozen=True)
class Hello:
    """Panel -> station at boot and on Query: protocol version, firmware, LCD size."""

    protocol: int
    firmware: str
    cols: int
    rows: int
    TYPE: ClassVar[str] = "HELLO"

    def fields(self) -> list[str]:
        return [str(self.protocol), self.firmware, str(self.cols), str(self.rows)]

    @classmethod
    def parse(cls, f: list[str]) -> "Hello":
        if not _FIRMWARE.match(f[1]):
            raise PanelFrameError("bad_fields", f"firmware {f[1]!r} must be 1-16 of A-Z a-z 0-9 . _ + -")
        return cls(_uint(f[0], "protocol", 1, 99), f[1], _uint(f[2], "cols", 1, MAX_TEXT),
                   _uint(f[3], "rows", 1, MAX_LINES))


@dataclass(frozen=True)
class Query:
    """Station -> panel: answer with Hello (the station starts with it)."""

    TYPE: ClassVar[str] = "QUERY"

    def fields(self) -> list[str]:
        return []

    @classmethod
    def parse(cls, f: list[str]) -> "Query":
        return cls()


@dataclass(frozen=True)
class LcdLine:
    """Station -> panel: replace LCD line `line` (0 = top) with `text`, padded with
    spaces to the display width (text may contain commas, not '$' or '*')."""

    line: int
    text: str
    TYPE: ClassVar[str] = "LCD"
    MAXSPLIT: ClassVar[int] = 1  # the text is the rest of the frame

    def fields(self) -> list[str]:
        return [str(self.line), self.text]

    @classmethod
    def parse(cls, f: list[str]) -> "LcdLine":
        if len(f[1]) > MAX_TEXT:
            raise PanelFrameError("bad_fields", f"text is {len(f[1])} chars, at most {MAX_TEXT}")
        return cls(_uint(f[0], "line", 0, MAX_LINES - 1), f[1])


@dataclass(frozen=True)
class Clear:
    """Station -> panel: blank every LCD line."""

    TYPE: ClassVar[str] = "CLR"

    def fields(self) -> list[str]:
        return []

    @classmethod
    def parse(cls, f: list[str]) -> "Clear":
        return cls()


@dataclass(frozen=True)
class Led:
    """Station -> panel: status LED."""

    state: str
    TYPE: ClassVar[str] = "LED"

    def fields(self) -> list[str]:
        return [self.state]

    @classmethod
    def parse(cls, f: list[str]) -> "Led":
        return cls(_choice(f[0], "state", LED_STATES))


@dataclass(frozen=True)
class Beep:
    """Station -> panel: sound the buzzer for `ms` milliseconds (1..5000)."""

    ms: int
    TYPE: ClassVar[str] = "BEEP"

    def fields(self) -> list[str]:
        return [str(self.ms)]

    @classmethod
    def parse(cls, f: list[str]) -> "Beep":
        return cls(_uint(f[0], "ms", 1, 5000))


@dataclass(frozen=True)
class Ack:
    """Station -> panel: key frame `seq` was received (stops its repetition)."""

    seq: int
    TYPE: ClassVar[str] = "ACK"

    def fields(self) -> list[str]:
        return [str(self.seq)]

    @classmethod
    def parse(cls, f: list[str]) -> "Ack":
        return cls(_uint(f[0], "seq", 0, 255))


PanelFrame = Union[Key, Heartbeat, Hello, Query, LcdLine, Clear, Led, Beep, Ack]
FRAME_TYPES: dict[str, type] = {c.TYPE: c for c in (Key, Heartbeat, Hello, Query, LcdLine,
                                                     Clear, Led, Beep, Ack)}
_ARITY = {"KEY": 2, "HB": 1, "HELLO": 4, "QUERY": 0, "LCD": 2, "CLR": 0, "LED": 1,
          "BEEP": 1, "ACK": 1}


# --- encoding / parsing ---------------------------------------------------------------

def encode(frame: PanelFrame) -> bytes:
    """The wire bytes of a frame; PanelFrameError if a field cannot be sent."""
    fields = frame.fields()
    for i, field in enumerate(fields):
        last_text = isinstance(frame, LcdLine) and i == len(fields) - 1
        if not is_text_ok(field) or ("," in field and not last_text):
            raise PanelFrameError("bad_fields", f"{frame.TYPE} field {field!r} has a character"
                                  " that cannot be sent (printable ASCII without $ * ,)")
    body = ",".join([frame.TYPE, *fields]).encode("ascii")
    wire = b"$" + body + b"*%02X\n" % checksum(body)
    if len(wire) > MAX_FRAME:
        raise PanelFrameError("overlong", f"{frame.TYPE} frame is {len(wire)} bytes, at most {MAX_FRAME}")
    # Validate through the parser: an encoder must never produce what the reader rejects.
    parse_frame(wire[1:-1])
    return wire


def parse_frame(line: bytes) -> PanelFrame:
    """Parse one frame without its leading '$' and trailing newline ('\\r' allowed)."""
    if line.endswith(b"\r"):
        line = line[:-1]
    for pos, b in enumerate(line):
        if not 0x20 <= b <= 0x7E:
            raise PanelFrameError("malformed", f"byte 0x{b:02X} at {pos + 1} is not printable ASCII")
    star = line.rfind(b"*")
    if star < 0 or len(line) - star != 3:
        raise PanelFrameError("malformed", "no '*HH' checksum at the end")
    body, hexits = line[:star], line[star + 1:].decode("ascii")
    if not all(c in "0123456789abcdefABCDEF" for c in hexits):
        raise PanelFrameError("malformed", f"checksum {hexits!r} is not two hex digits")
    if int(hexits, 16) != checksum(body):
        raise PanelFrameError("bad_checksum",
                              f"checksum {hexits} but the body XORs to {checksum(body):02X}")
    text = body.decode("ascii")
    kind, _, rest = text.partition(",")
    cls = FRAME_TYPES.get(kind)
    if cls is None:
        raise PanelFrameError("unknown_type", f"frame type {kind[:12]!r} is not known")
    arity = _ARITY[kind]
    if arity == 0:
        fields: list[str] = []
        if rest or "," in text:
            raise PanelFrameError("bad_fields", f"{kind} takes no fields")
    else:
        fields = rest.split(",", getattr(cls, "MAXSPLIT", -1)) if "," in text else []
        if len(fields) != arity:
            raise PanelFrameError("bad_fields", f"{kind} takes {arity} field(s), got {len(fields)}")
    return cls.parse(fields)


class FrameReader:
    """Incremental parser: `feed(bytes)` returns the frames completed by those bytes.

    A '$' always starts a new frame (a partial one before it counts as truncated); a
    frame longer than max_frame is dropped as overlong and bytes are skipped up to the
    next newline or '$'. With `timeout_s`, a partial frame whose bytes stopped arriving
    for longer than that (times passed to feed/expire) is dropped as truncated.
    Bytes outside any frame are counted in `noise_bytes`.
    """

    def __init__(self, max_frame: int = MAX_FRAME, timeout_s: float | None = 0.5) -> None:
        self.max_frame = max_frame
        self.timeout_s = timeout_s
        self.stats: dict[str, int] = {"ok": 0, **{r: 0 for r in REJECT_REASONS},
                                      "noise_bytes": 0}
        self.last_error = ""
        self._buf = bytearray()
        self._in_frame = False
        self._discarding = False
        self._last_byte_at: float | None = None

    @property
    def rejected(self) -> int:
        return sum(self.stats[r] for r in REJECT_REASONS)

    def _reject(self, reason: str, message: str) -> None:
        self.stats[reason] += 1
        self.last_error = f"{reason}: {message}"

    def expire(self, now: float) -> None:
        """Drop a partial frame that has been silent for longer than timeout_s."""
        if (self._in_frame and self.timeout_s is not None and self._last_byte_at is not None
                and now - self._last_byte_at > self.timeout_s):
            self._reject("truncated", f"{len(self._buf) + 1} bytes then silence")
            self._in_frame = False
            self._buf.clear()

    def feed(self, data: bytes, now: float | None = None) -> list[PanelFrame]:
        if now is not None:
            self.expire(now)
            if data:
                self._last_byte_at = now
        out: list[PanelFrame] = []
        for b in bytes(data):
            if b == START:
                if self._in_frame:
                    self._reject("truncated", f"new '$' after {len(self._buf) + 1} bytes")
                self._in_frame, self._discarding = True, False
                self._buf.clear()
            elif self._discarding:
                if b == END:
                    self._discarding = False
            elif not self._in_frame:
                self.stats["noise_bytes"] += 1
            elif b == END:
                self._in_frame = False
                self._finish(out)
            elif len(self._buf) + 2 >= self.max_frame:  # '$' + body + this byte + '\n'
                self._reject("overlong", f"no newline within {self.max_frame} bytes")
                self._in_frame, self._discarding = False, True
                self._buf.clear()
            else:
                self._buf.append(b)
        return out

    def _finish(self, out: list[PanelFrame]) -> None:
        try:
            frame = parse_frame(bytes(self._buf))
        except PanelFrameError as exc:
            self._reject(exc.reason, str(exc))
        else:
            self.stats["ok"] += 1
            out.append(frame)
        finally:
            self._buf.clear()
