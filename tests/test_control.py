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

from station.control import (MAX_CLIENTS, ControlError, DaemonNotRunning, StatusServer, query_status,
                             request)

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


def _idle_clients(sock: Path, n: int) -> list[socket.socket]:
    """Connections from the owner that send nothing (a hung `station status`, a port scanner)."""
    out = []
    for _ in range(n):
        c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        c.connect(str(sock))
        out.append(c)
    return out


def test_idle_connections_do_not_keep_the_owner_waiting(short_dir):
    # issue 13 defect 8: one connection at a time with a 2 s timeout each, so five idle
    # clients made `station status` report a stalled main loop
    sock = short_dir / "s.sock"
    with StatusServer(sock, lambda: {"state": "idle"}, timeout_s=2.0):
        idle = _idle_clients(sock, 5)
        try:
            t0 = time.monotonic()
            assert query_status(sock, timeout_s=1.0) == {"state": "idle"}
            assert time.monotonic() - t0 < 0.5
        finally:
            for c in idle:
                c.close()


def test_connections_beyond_the_bound_are_told_busy_at_once(short_dir):
    sock = short_dir / "s.sock"
    with StatusServer(sock, lambda: {"state": "idle"}, timeout_s=2.0) as srv:
        idle = _idle_clients(sock, MAX_CLIENTS)
        try:
            time.sleep(0.1)  # let the server take them all
            t0 = time.monotonic()
            with pytest.raises(ControlError, match="busy"):
                query_status(sock, timeout_s=1.0)
            assert time.monotonic() - t0 < 0.5 and srv.busy == 1
        finally:
            for c in idle:
                c.close()
        # the slots come back as the idle clients go
        assert wait_until(lambda: srv.clients == 0, 3.0)
        assert query_status(sock) == {"state": "idle"}


def test_a_timeout_does_not_blame_the_main_loop(short_dir):
    """The socket is served by its own threads: a client that gets no answer learns that
    the server is busy or stuck; whether the main loop stalls is the daemon's status
    (`loop_age_s`, the watchdog's view), not a guess from a slow reply."""
    import threading

    gate = threading.Event()
    sock = short_dir / "s.sock"
    with StatusServer(sock, lambda: gate.wait(3) and {}):
        with pytest.raises(ControlError) as e:
            query_status(sock, timeout_s=0.3)
        gate.set()
    assert "did not answer" in str(e.value) and "main loop" not in str(e.value)


def wait_until(cond, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return False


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


def _pid_socket_inodes(pid: int) -> set[str]:
    out = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            out.add(target[8:-1])
    return out


def _net_table(pid: int, name: str) -> list[list[str]]:
    try:
        return [ln.split() for ln in Path(f"/proc/{pid}/net/{name}").read_text().splitlines()[1:]]
    except FileNotFoundError:
        return []


def test_station_run_opens_no_tcp_or_udp_socket(short_dir, tmp_path):
    """The daemon itself (`station run --sim`, simulated devices on pseudo-terminals), not
    just an in-process server: every socket it holds is a Unix socket."""
    import signal
    import subprocess
    import sys

    import yaml

    root = Path(__file__).resolve().parents[1]
    doc = yaml.safe_load((root / "profiles" / "station-sim.yaml").read_text())
    for cam in doc["station"]["cameras"]:
        cam["width"], cam["height"] = 160, 115
    station = tmp_path / "station.yaml"
    station.write_text(yaml.safe_dump(doc))
    sock = short_dir / "station.sock"
    env = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}
    p = subprocess.Popen([sys.executable, "-m", "station.cli", "run", "--sim", "--station", str(station),
                          "--profile", str(root / "profiles" / "massoniana-1y.yaml"), "--data-dir",
                          str(tmp_path / "data"), "--socket", str(sock), "--views", "2"],
                         cwd=root, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        def up():
            try:
                return query_status(sock, timeout_s=1.0)
            except ControlError:
                assert p.poll() is None, p.communicate()[0]
                return None
        assert wait_until(lambda: (s := up()) and s["state"] == "idle", 90), "station run did not come up"
        time.sleep(0.2)
        mine = _pid_socket_inodes(p.pid)
        unix = _net_table(p.pid, "unix")
        listening = {row[6] for row in unix if len(row) > 7 and row[7] == str(sock)}
        assert listening and listening <= mine  # positive control: its status socket is seen
        for table in ("tcp", "tcp6", "udp", "udp6", "raw", "raw6"):
            inet = {row[9] for row in _net_table(p.pid, table) if len(row) > 9}
            assert not mine & inet, f"station run holds an inet socket ({table})"
        assert up()["loop_age_s"] < 5.0  # the main loop's own liveness is in its status
        p.send_signal(signal.SIGTERM)
        out, _ = p.communicate(timeout=30)
        assert p.returncode == 0, out
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()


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
