"""Byte links between a simulated serial device and its client, with a tap on the wire.

`PtyLink` is a null-modem cable made of two pseudo-terminals: the device opens one
slave (`device_path`), the client the other (`url`), and two threads pump bytes
between the masters, so both ends go through the real termios path of a serial port.
`SocketLink` puts a TCP listener (`socket://127.0.0.1:PORT`) in front of the same
device pty, for clients that open serial URLs over the network.

Both cut the device's replies into Modbus RTU frames and hand every frame to a `Tap`,
which may drop, alter or delay it: that is where the fault menu acts, below pymodbus's
framing and CRC, exactly where a flaky RS-485 line would.
"""

from __future__ import annotations

import logging
import os
import select
import socket
import threading
import time
import tty
from typing import Protocol

log = logging.getLogger(__name__)

_POLL_S = 0.02  # how often pump threads look at their stop flag
_FLUSH_S = 0.02  # a partial frame older than this is passed on as it is (line noise)


class Tap(Protocol):
    def on_request(self, data: bytes) -> bytes:
        """Bytes from the client to the device; return what reaches the device."""

    def on_reply(self, frame: bytes) -> tuple[bytes, float]:
        """One reply frame from the device; return (bytes to send, delay in s)."""


class PassThrough:
    """A perfect cable."""

    def on_request(self, data: bytes) -> bytes:
        return data

    def on_reply(self, frame: bytes) -> tuple[bytes, float]:
        return frame, 0.0


def rtu_reply_length(buf: bytes) -> int | None:
    """Length of the Modbus RTU reply frame at the start of `buf` (None: need more).

    An unknown function code yields len(buf): garbage is passed on whole, not held.
    """
    if len(buf) < 3:
        return None
    fc = buf[1]
    if fc & 0x80:
        n = 5  # unit, fc|0x80, exception code, crc(2)
    elif fc in (1, 2, 3, 4, 23):
        n = 3 + buf[2] + 2  # unit, fc, byte count, data, crc
    elif fc in (5, 6, 15, 16):
        n = 8  # unit, fc, address(2), value/count(2), crc
    else:
        return len(buf)
    return n if len(buf) >= n else None


class ReplySplitter:
    """Accumulates device bytes and yields whole reply frames."""

    def __init__(self) -> None:
        self._buf = b""
        self._since = 0.0

    def feed(self, data: bytes) -> list[bytes]:
        if data and not self._buf:
            self._since = time.monotonic()
        self._buf += data
        frames = []
        while self._buf:
            n = rtu_reply_length(self._buf)
            if n is None:
                break
            frames.append(self._buf[:n])
            self._buf = self._buf[n:]
            self._since = time.monotonic()
        return frames

    def stale(self) -> bytes:
        """A partial frame that has waited too long, taken out of the buffer."""
        if self._buf and time.monotonic() - self._since > _FLUSH_S:
            out, self._buf = self._buf, b""
            return out
        return b""


def _open_pty() -> tuple[int, int, str]:
    master, slave = os.openpty()
    tty.setraw(slave)  # no echo, no line discipline until the real user opens it
    os.set_blocking(master, False)
    return master, slave, os.ttyname(slave)


def _write_all(fd: int, data: bytes, what: str) -> None:
    while data:
        try:
            n = os.write(fd, data)
        except BlockingIOError:
            log.warning("%s: pty buffer full, %d bytes dropped", what, len(data))
            return
        data = data[n:]


class _Link:
    """The device side: a pty whose slave the simulated device opens."""

    def __init__(self, tap: Tap | None = None) -> None:
        self.tap: Tap = tap or PassThrough()
        self._dev_master, self._dev_slave, self.device_path = _open_pty()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._closed = False

    @property
    def url(self) -> str:
        """What a client opens (a pty path or socket:// URL)."""
        raise NotImplementedError

    def _start(self, *targets) -> None:
        for target in (self._pump_replies, *targets):
            t = threading.Thread(target=target, name=f"link-{target.__name__}", daemon=True)
            t.start()
            self._threads.append(t)

    def _front_write(self, data: bytes) -> None:
        raise NotImplementedError

    def _to_device(self, data: bytes) -> None:
        data = self.tap.on_request(data)
        if data:
            _write_all(self._dev_master, data, f"link to {self.device_path}")

    def _pump_replies(self) -> None:
        splitter = ReplySplitter()
        while not self._stop.is_set():
            ready, _, _ = select.select([self._dev_master], [], [], _POLL_S)
            frames = []
            if ready:
                try:
                    data = os.read(self._dev_master, 4096)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:
                    break  # closed under us
                frames = splitter.feed(data)
            if stale := splitter.stale():
                frames.append(stale)
            for frame in frames:
                out, delay = self.tap.on_reply(frame)
                if out and delay > 0:  # late, without holding up later frames
                    timer = threading.Timer(delay, self._send_late, (out,))
                    timer.daemon = True
                    timer.start()
                elif out:
                    self._front_write(out)

    def _send_late(self, data: bytes) -> None:
        if self._stop.is_set():
            return
        try:
            self._front_write(data)
        except OSError as e:  # the link closed while the reply was waiting
            log.debug("late reply not sent: %s", e)

    def _close_front(self) -> None:
        pass

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._close_front()
        for fd in (self._dev_master, self._dev_slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class PtyLink(_Link):
    """Null-modem cable: client pty <-> pump threads (with the tap) <-> device pty."""

    def __init__(self, tap: Tap | None = None) -> None:
        super().__init__(tap)
        self._front_master, self._front_slave, self.front_path = _open_pty()
        self._start(self._pump_requests)

    @property
    def url(self) -> str:
        return self.front_path

    def _front_write(self, data: bytes) -> None:
        _write_all(self._front_master, data, f"link to {self.front_path}")

    def _pump_requests(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self._front_master], [], [], _POLL_S)
            if not ready:
                continue
            try:
                data = os.read(self._front_master, 4096)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                break
            self._to_device(data)

    def _close_front(self) -> None:
        for fd in (self._front_master, self._front_slave):
            try:
                os.close(fd)
            except OSError:
                pass


class SocketLink(_Link):
    """A TCP listener in front of the device pty; one client connection at a time
    (a newer connection replaces the older one, like re-plugging a cable)."""

    def __init__(self, port: int = 0, host: str = "127.0.0.1", tap: Tap | None = None) -> None:
        super().__init__(tap)
        self._listener = socket.create_server((host, port))
        self.host, self.port = self._listener.getsockname()[:2]
        self._conn: socket.socket | None = None
        self._conn_lock = threading.Lock()
        self._start(self._pump_requests)

    @property
    def url(self) -> str:
        return f"socket://{self.host}:{self.port}"

    def _front_write(self, data: bytes) -> None:
        with self._conn_lock:
            conn = self._conn
        if conn is None:
            return
        try:
            conn.sendall(data)
        except OSError as e:
            log.info("%s: client went away while replying (%s)", self.url, e)

    def _replace_conn(self, conn: socket.socket | None) -> None:
        with self._conn_lock:
            old, self._conn = self._conn, conn
        if old is not None:
            old.close()

    def _pump_requests(self) -> None:
        while not self._stop.is_set():
            with self._conn_lock:
                conn = self._conn
            watch = [self._listener] + ([conn] if conn else [])
            ready, _, _ = select.select(watch, [], [], _POLL_S)
            if self._listener in ready:
                new, _ = self._listener.accept()
                new.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self._replace_conn(new)
                continue
            if conn is not None and conn in ready:
                try:
                    data = conn.recv(4096)
                except OSError:
                    data = b""
                if not data:
                    self._replace_conn(None)  # client closed
                    continue
                self._to_device(data)

    def _close_front(self) -> None:
        self._replace_conn(None)
        self._listener.close()
