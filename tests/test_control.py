"""The status socket: owner-only (mode, directory and peer uid), round trip, no TCP."""

from __future__ import annotations

import json
import os
import socket
import stat
import tempfile
import time
from pathlib import Path

import pytest

from station.control import (ControlError, DaemonNotRunning, StatusServer, query_status, request)

NOBODY = 65534


@pytest.fixture
def short_dir():
    # Unix socket paths are limited to 107 bytes; a world-traversable top dir lets the
    # cross-user tests reach (or be refused at) the inner levels
    d = Path(tempfile.mkdtemp(prefix="stc-", dir="/tmp"))
    os.chmod(d, 0o711)
    yield d
    for p in sorted(d.rglob("*"), reverse=True):
        p.unlink() if not p.is_dir() else p.rmdir()
    d.rmdir()


def test_round_trip_and_modes(short_dir):
    sock = short_dir / "run" / "station.sock"
    state = {"state": "idle", "view": None, "scan": None}
    with StatusServer(sock, lambda: dict(state)) as srv:
        assert stat.S_IMODE(os.stat(sock).st_mode) == 0o600 and stat.S_ISSOCK(os.stat(sock).st_mode)
        assert stat.S_IMODE(os.stat(sock.parent).st_mode) == 0o700
        assert query_status(sock) == state
        state.update(state="scanning", view=12, scan="20261212_P-1_1")
        assert query_status(sock)["view"] == 12
        assert request(sock, "ping")["pid"] == os.getpid()
        assert "unknown request" in request(sock, "rm -rf /")["error"]
        assert srv.requests == 4
    assert not sock.exists()  # removed on stop


def test_status_callback_error_is_reported(short_dir):
    def broken():
        raise RuntimeError("turntable driver gone")
    with StatusServer(short_dir / "s.sock", broken):
        with pytest.raises(ControlError, match="turntable driver gone"):
            query_status(short_dir / "s.sock")


def test_no_daemon_is_a_clear_error(short_dir):
    with pytest.raises(DaemonNotRunning, match="does not exist"):
        query_status(short_dir / "none.sock")
    stale = short_dir / "stale.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(stale))
    s.close()  # a socket file nobody listens on (a daemon that died)
    with pytest.raises(DaemonNotRunning, match="stale socket"):
        query_status(stale)
    # a new daemon replaces the stale socket, but refuses to take over a live one or a plain file
    with StatusServer(stale, lambda: {"ok": 1}):
        assert query_status(stale) == {"ok": 1}
        with pytest.raises(ControlError, match="already answering"):
            StatusServer(stale, dict).start()
    (short_dir / "file").write_text("x")
    with pytest.raises(ControlError, match="not a socket"):
        StatusServer(short_dir / "file", dict).start()
    with pytest.raises(ControlError, match="longer than 107 bytes"):
        query_status(short_dir / ("x" * 120))


def _as_nobody(path: Path) -> str:
    """Query from a forked child running as uid nobody; returns the error class + message."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # child
        try:
            os.close(r)
            os.setgid(NOBODY)
            os.setuid(NOBODY)
            try:
                out = json.dumps(query_status(path, timeout_s=2.0))
            except ControlError as e:
                out = f"{type(e).__name__}: {e}"
            os.write(w, out.encode())
        finally:
            os._exit(0)
    os.close(w)
    data = b""
    while chunk := os.read(r, 65536):
        data += chunk
    os.close(r)
    os.waitpid(pid, 0)
    return data.decode()


def test_other_users_are_refused_at_every_layer(short_dir):
    sock = short_dir / "run" / "station.sock"
    with StatusServer(sock, lambda: {"secret": "plant ids"}) as srv:
        # 1) the 0700 directory
        assert "permission denied" in _as_nobody(sock)
        # 2) the 0600 socket file, with the directory opened up
        os.chmod(sock.parent, 0o711)
        assert "permission denied" in _as_nobody(sock)
        # 3) the peer uid check, with the file opened up too
        os.chmod(sock, 0o666)
        reply = _as_nobody(sock)
        assert "refused: permission denied" in reply and "plant ids" not in reply
        assert srv.refused == 1
        assert query_status(sock) == {"secret": "plant ids"}  # the owner still gets in


def _socket_inodes() -> set[str]:
    out = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            out.add(target[8:-1])
    return out


def _proc_net_inodes(name: str) -> set[str]:
    try:
        lines = Path(f"/proc/self/net/{name}").read_text().splitlines()[1:]
    except FileNotFoundError:
        return set()
    col = 9 if name.startswith(("tcp", "udp")) else 6
    return {ln.split()[col] for ln in lines if len(ln.split()) > col}


def test_no_tcp_or_udp_socket_is_opened(short_dir):
    before = _socket_inodes()
    with StatusServer(short_dir / "s.sock", lambda: {}):
        query_status(short_dir / "s.sock")
        time.sleep(0.05)
        mine = _socket_inodes() - before
        assert mine, "expected the server's own socket among this process's fds"
        assert mine & _proc_net_inodes("unix")  # positive control: it is a Unix socket
        for table in ("tcp", "tcp6", "udp", "udp6"):
            assert not mine & _proc_net_inodes(table), f"an inet socket ({table}) was opened"


def test_station_status_command(short_dir, tmp_path):
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    sock = short_dir / "station.sock"

    def station(*a):
        return subprocess.run([sys.executable, "-m", "station.cli", "status", "--socket", str(sock), *a],
                              capture_output=True, text=True, cwd=root, timeout=60)
    r = station("--data-dir", str(tmp_path))
    assert r.returncode == 3 and "no station daemon is running" in r.stderr
    with StatusServer(sock, lambda: {"state": "scanning", "progress": {"view": 12, "views": 72}}):
        r = station("--json")
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["daemon"] == {"state": "scanning", "progress": {"view": 12, "views": 72}}
        r = station()
        assert "state: scanning" in r.stdout and "view: 12" in r.stdout
