"""The daemon's status socket: a Unix stream socket only its owner can open, no TCP.

`station status` connects, sends one line ("status\\n") and reads one JSON line back.
The socket file is created with mode 0600 (under a 0700 directory when we create it),
and each peer's uid is checked with SO_PEERCRED as well, so another local user cannot
even ask; a station without network stays without a listening port.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import socket
import stat
import struct
import threading
from pathlib import Path
from typing import Callable

log = logging.getLogger(__name__)
SOCKET_NAME = "station.sock"
MAX_REQUEST = 4096
# Clients served at once, each in its own thread with its own timeout: idle or slow
# clients cannot keep the owner's `station status` waiting, nor pile up threads.
MAX_CLIENTS = 8
_MAX_PATH = 107  # sun_path is 108 bytes with the terminating NUL


class ControlError(RuntimeError):
    """The status socket cannot be served or reached (the message says why and what to do)."""


class DaemonNotRunning(ControlError):
    pass


def default_socket_path(data_dir: Path | None = None) -> Path:
    """$STATION_SOCKET, else systemd's RuntimeDirectory (/run/station), else <data_dir>/station.sock."""
    if os.environ.get("STATION_SOCKET"):
        return Path(os.environ["STATION_SOCKET"])
    runtime = os.environ.get("RUNTIME_DIRECTORY")
    if runtime:
        return Path(runtime.split(":")[0]) / SOCKET_NAME
    if Path("/run/station").is_dir():
        return Path("/run/station") / SOCKET_NAME
    return Path(data_dir or "station-data") / SOCKET_NAME


def _check_length(path: Path) -> None:
    if len(os.fsencode(str(path))) > _MAX_PATH:
        raise ControlError(f"socket path {path} is longer than {_MAX_PATH} bytes (a Unix socket limit); "
                           f"use a shorter --socket / STATION_SOCKET")


def _peer_uid(conn: socket.socket) -> int:
    creds = conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    return struct.unpack("3i", creds)[1]


class StatusServer:
    """Answers "status" (the daemon's get_status() as JSON), "ping", and the commands in
    `actions` (e.g. "ack", "stop", "estop": name -> callable queuing it) on a Unix socket."""

    def __init__(self, socket_path: Path, get_status: Callable[[], dict], timeout_s: float = 2.0,
                 actions: dict[str, Callable[[], None]] | None = None):
        self.socket_path = Path(socket_path)
        self.get_status = get_status
        self.actions = dict(actions or {})
        self.timeout_s = timeout_s
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._slots = threading.BoundedSemaphore(MAX_CLIENTS)
        self._count_lock = threading.Lock()
        self.requests = 0
        self.refused = 0
        self.busy = 0  # connections turned away because MAX_CLIENTS were being served
        self.clients = 0  # being served now

    def start(self) -> "StatusServer":
        p = self.socket_path
        _check_length(p)
        if not p.parent.exists():
            p.parent.mkdir(mode=0o700, parents=True)
            os.chmod(p.parent, 0o700)  # mkdir's mode is filtered by the umask
        self._remove_stale()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        old = os.umask(0o177)  # the file is born 0600: no window where others could connect
        try:
            sock.bind(str(p))
        except OSError as e:
            sock.close()
            raise ControlError(f"cannot create the status socket {p}: {e.strerror}") from None
        finally:
            os.umask(old)
        os.chmod(p, 0o600)
        sock.listen(8)
        sock.settimeout(0.2)
        self._sock = sock
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="status-socket", daemon=True)
        self._thread.start()
        log.info("status socket %s (mode 0600)", p)
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None
            try:
                self.socket_path.unlink()
            except FileNotFoundError:
                pass

    def __enter__(self) -> "StatusServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _remove_stale(self) -> None:
        p = self.socket_path
        try:
            st = os.lstat(p)
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise ControlError(f"{p} exists and is not a socket; refusing to replace it")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        probe.settimeout(0.5)
        try:
            probe.connect(str(p))
        except OSError:
            p.unlink()  # left by a daemon that died: nobody answers
            return
        finally:
            probe.close()
        raise ControlError(f"another station daemon is already answering on {p}")

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except socket.timeout:
                continue
            except OSError as e:
                if self._stop.is_set():
                    return
                log.warning("status socket accept failed: %s", e)
                continue
            if not self._slots.acquire(blocking=False):
                self._turn_away(conn)
                continue
            self._count(clients=1)
            threading.Thread(target=self._client, args=(conn,), name="status-client", daemon=True).start()

    def _client(self, conn: socket.socket) -> None:
        try:
            with conn:
                self._answer(conn)
        except OSError as e:  # a client that hung up early or timed out must not stop the server
            log.debug("status client: %s", e)
        finally:
            self._count(clients=-1)
            self._slots.release()

    def _turn_away(self, conn: socket.socket) -> None:
        """Every slot is taken: say so at once instead of leaving the client to time out."""
        self._count(busy=1)
        with conn:
            try:
                conn.settimeout(0.05)
                try:
                    conn.recv(MAX_REQUEST)  # unread data would turn the close into a reset
                except socket.timeout:
                    pass
                conn.sendall(json.dumps({"ok": False, "error": f"busy: {MAX_CLIENTS} connections are "
                                         f"being served; try again"}).encode("utf-8") + b"\n")
            except OSError as e:
                log.debug("status client turned away: %s", e)

    def _count(self, **deltas: int) -> None:
        with self._count_lock:
            for k, d in deltas.items():
                setattr(self, k, getattr(self, k) + d)

    def _answer(self, conn: socket.socket) -> None:
        conn.settimeout(self.timeout_s)
        buf = b""  # read the request first: closing on unread data would reset the reply
        while b"\n" not in buf and len(buf) < MAX_REQUEST:
            chunk = conn.recv(MAX_REQUEST)
            if not chunk:
                break
            buf += chunk
        if _peer_uid(conn) not in (os.getuid(), 0):
            self._count(refused=1)
            conn.sendall(b'{"ok": false, "error": "permission denied"}\n')
            return
        cmd = buf.split(b"\n", 1)[0].decode("utf-8", "replace").strip()
        self._count(requests=1)
        if cmd == "status":
            try:
                reply = {"ok": True, "status": self.get_status()}
            except Exception as e:  # the daemon's status callback failing is reported, not fatal
                reply = {"ok": False, "error": f"status failed: {type(e).__name__}: {e}"}
        elif cmd == "ping":
            reply = {"ok": True, "pong": True, "pid": os.getpid()}
        elif cmd in self.actions:
            self.actions[cmd]()
            reply = {"ok": True, "queued": cmd}
        else:
            known = ", ".join(repr(c) for c in ("status", "ping", *self.actions))
            reply = {"ok": False, "error": f"unknown request {cmd[:40]!r} (expected one of {known})"}
        conn.sendall((json.dumps(reply, default=str) + "\n").encode("utf-8"))


def request(socket_path: Path, command: str = "status", timeout_s: float = 2.0) -> dict:
    p = Path(socket_path)
    _check_length(p)
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
    s.settimeout(timeout_s)
    try:
        try:
            s.connect(str(p))
        except FileNotFoundError:
            raise DaemonNotRunning(f"no station daemon is running: {p} does not exist "
                                   f"(start it with `systemctl start station` or `station run`)") from None
        except ConnectionRefusedError:
            raise DaemonNotRunning(f"no station daemon is running: nothing answers on {p} "
                                   f"(a stale socket left by a daemon that stopped)") from None
        except PermissionError:
            raise ControlError(f"permission denied on {p}: the status socket is owner-only; "
                               f"run as the station user (sudo -u station station status) or root") from None
        except socket.timeout:
            raise ControlError(f"the station daemon did not accept on {p} within {timeout_s} s") from None
        try:
            s.sendall(command.encode("utf-8") + b"\n")
            buf = b""
            while not buf.endswith(b"\n"):
                chunk = s.recv(65536)
                if not chunk:
                    break
                buf += chunk
        except socket.timeout:
            # the socket has its own threads: a late reply says nothing about the main loop
            # (the daemon's status reports that: loop_age_s)
            raise ControlError(f"the station daemon did not answer on {p} within {timeout_s} s "
                               f"(its status server is busy or the process is stuck; "
                               f"see journalctl -u station)") from None
        except OSError as e:
            if e.errno in (errno.ECONNRESET, errno.EPIPE):
                raise ControlError(f"the station daemon closed {p} without answering") from None
            raise
    finally:
        s.close()
    try:
        reply = json.loads(buf.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise ControlError(f"{p}: the reply is not JSON: {buf[:80]!r}") from None
    if not isinstance(reply, dict):
        raise ControlError(f"{p}: expected a JSON object, got {type(reply).__name__}")
    return reply


def query_status(socket_path: Path, timeout_s: float = 2.0) -> dict:
    """The running daemon's status dict; DaemonNotRunning / ControlError with the reason."""
    reply = request(socket_path, "status", timeout_s)
    if not reply.get("ok"):
        raise ControlError(f"the station daemon refused: {reply.get('error')}")
    return reply["status"]
