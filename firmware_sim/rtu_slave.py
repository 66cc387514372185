"""A Modbus RTU slave's wire side: frames by the inter-frame gap, its own unit id only.

Why not pymodbus's server: on a shared RS-485 bus a slave must stay silent for every
frame that is not addressed to it (other unit ids, broadcast, bad CRC, noise) and must
resynchronise on the next gap, and it must answer exception 01 for any function code
it does not implement. pymodbus's server answered other unit ids, implemented
functions the controller's contract does not have, and lost its framing after noise;
this is the few rules a firmware's RTU layer follows, and nothing else.

Framing (docs/turntable-modbus.md, "Link"): bytes that follow each other closer than
the gap belong to one frame; a silence of `gap_s` ends it. A request of the contract's
functions whose length is known and whose CRC checks out is answered as soon as its
last byte is in (no wait for the gap), and may be followed by the next one without a
gap (a slow reader sees both at once); noise before such a frame is skipped (the frame
is found by its CRC); anything else that does not check out is dropped at the gap,
silently, as a firmware drops line noise.
"""

from __future__ import annotations

import logging
import os
import select
import termios
import threading
import tty
from collections.abc import Callable

log = logging.getLogger(__name__)

BROADCAST = 0
MIN_GAP_S = 0.002  # a pty / socket has no character timing: at least this much silence ends a frame


def crc16(data: bytes) -> int:
    """Modbus CRC-16 (polynomial 0xA001 reflected, initial 0xFFFF)."""
    crc = 0xFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def with_crc(frame: bytes) -> bytes:
    c = crc16(frame)
    return frame + bytes((c & 0xFF, c >> 8))


def crc_ok(frame: bytes) -> bool:
    return len(frame) >= 4 and crc16(frame[:-2]) == frame[-2] | (frame[-1] << 8)


def request_length(buf: bytes) -> int | None:
    """Length of the request frame at the start of `buf` for the function codes of the
    contract (their requests have a known size); None when unknown or not yet decidable."""
    if len(buf) < 2:
        return None
    fc = buf[1]
    if fc in (1, 3, 4, 5, 6):
        return 8  # unit, fc, address(2), count/value(2), crc(2)
    if fc in (15, 16):
        return 9 + buf[6] if len(buf) >= 7 else None  # ... byte count, data, crc
    return None


def split_frames(chunk: bytes) -> list[bytes]:
    """The frames of one gap-delimited chunk. Usually the chunk is one frame (kept if its
    CRC is valid, whatever its function); frames that arrived without a gap between them
    are taken apart by their known lengths; noise before a whole known-length frame is
    skipped (the frame is found by its CRC); anything else is noise, dropped."""
    out = []
    while chunk:
        n = request_length(chunk)
        if n is not None and n < len(chunk) and crc_ok(chunk[:n]):
            out.append(chunk[:n])
            chunk = chunk[n:]
            continue
        if crc_ok(chunk):
            out.append(chunk)
            break
        # noise glued to a frame (a reader that was not scheduled during the gap cannot
        # see it): hunt for a whole known-length frame after the noise, by its CRC
        for i in range(1, len(chunk) - 7):
            n = request_length(chunk[i:])
            if n is not None and i + n <= len(chunk) and crc_ok(chunk[i:i + n]):
                log.debug("rtu slave: %d bytes of noise before a frame dropped", i)
                chunk = chunk[i:]
                break
        else:
            log.debug("rtu slave: %d bytes of noise dropped", len(chunk))
            break
    return out


class RtuSlave:
    """Serve `handler(pdu) -> reply pdu | None` for `unit_id` on the serial device `path`.

    The handler sees the PDU (function code + data) of each valid frame addressed to
    this unit; frames for other units and broadcasts never reach it and are never
    answered."""

    def __init__(self, path: str, unit_id: int, handler: Callable[[bytes], bytes | None],
                 baudrate: int = 115200) -> None:
        if not 1 <= unit_id <= 247:
            raise ValueError(f"unit id must be 1..247, got {unit_id}")
        self.unit_id = unit_id
        self.handler = handler
        self.gap_s = max(3.5 * 10 / baudrate, MIN_GAP_S)  # 3.5 characters of 10 bits
        self._fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self._fd)
        attrs = termios.tcgetattr(self._fd)
        attrs[2] = (attrs[2] & ~(termios.PARENB | termios.CSTOPB | termios.CSIZE)) | termios.CS8
        termios.tcsetattr(self._fd, termios.TCSANOW, attrs)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"rtu-slave-{unit_id}", daemon=True)

    def start(self) -> RtuSlave:
        self._thread.start()
        return self

    def _run(self) -> None:
        buf = b""
        while not self._stop.is_set():
            ready, _, _ = select.select([self._fd], [], [], self.gap_s if buf else 0.05)
            if ready:
                try:
                    data = os.read(self._fd, 4096)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:
                    break  # closed under us
                buf += data
                n = request_length(buf)
                if n is not None and len(buf) >= n and crc_ok(buf[:n]):
                    # a whole request of a known length: answer now, as firmware that counts
                    # bytes does (the gap only delimits what the length cannot tell)
                    frame, buf = buf[:n], buf[n:]
                    self._answer(frame)
                continue
            if buf:  # the gap: the frame (or frames) are complete
                chunk, buf = buf, b""
                for frame in split_frames(chunk):
                    self._answer(frame)

    def _answer(self, frame: bytes) -> None:
        unit = frame[0]
        if unit != self.unit_id:
            return  # another slave's frame, or a broadcast: never answered
        try:
            reply = self.handler(frame[1:-2])
        except Exception:  # noqa: BLE001 - a firmware bug must not kill the bus thread
            log.exception("rtu slave: handler failed on %s", frame.hex(" "))
            reply = bytes((frame[1] | 0x80, 0x04))
        if reply is not None:
            out = with_crc(bytes((unit,)) + reply)
            try:
                os.write(self._fd, out)
            except OSError as e:
                log.info("rtu slave: reply not sent: %s", e)

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        try:
            os.close(self._fd)
        except OSError:
            pass
