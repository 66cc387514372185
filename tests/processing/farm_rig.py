"""The real engine for the farm tests: redis-server and Celery workers in subprocesses,
a moto S3 server, scan folders. Everything waits for the state it needs (a reply, a
file, a job status), with a deadline; nothing sleeps for luck."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(cond, timeout_s: float, what: str, poll_s: float = 0.05, explain=None):
    """Poll `cond` until it is true; on timeout the error carries `explain()` (where
    every part stood), so a failure on a busy CI machine says why and not just when."""
    end = time.monotonic() + timeout_s
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > end:
            detail = ""
            if explain is not None:
                try:
                    detail = "\n" + explain()
                except Exception as e:  # noqa: BLE001 - the picture must not hide the timeout
                    detail = f"\n(cannot describe the state: {e!r})"
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}{detail}")
        time.sleep(poll_s)


def farm_picture(data_dirs, handover=None, app=None, workers=()) -> str:
    """Where every job, task and worker stands: the station's queue, the hand-over's
    tasks in flight with their result states, the broker's queue, each worker's log tail."""
    import json

    from station.queue import JobQueue

    lines = []
    for d in data_dirs:
        for j in JobQueue(d).jobs():
            lines.append(f"job {j['id']} {j['scan_id']}: {j['status']} attempts={j.get('attempts')} "
                         f"finished={j.get('finished_stages')} error={j.get('last_error')!r}")
    if handover is not None:
        lines.append(f"hand-over stats {handover.stats}, broker down since {handover.broker_down_since}")
        for jid, f in list(handover.in_flight.items()):
            state = "?"
            if app is not None:
                try:
                    state = app.AsyncResult(f.task_id).state
                except Exception as e:  # noqa: BLE001
                    state = f"unknown ({e})"
            lines.append(f"  in flight: job {jid} task {f.task_id} state {state} sent {time.time() - f.sent_at:.1f} s ago")
    if app is not None:
        try:
            from station.processing.celery_backend import farm_tasks

            lines.append("broker: " + json.dumps(farm_tasks(app)))
        except Exception as e:  # noqa: BLE001
            lines.append(f"broker unreadable: {e!r}")
    for w in workers:
        lines.append(f"--- worker {w.name} (exit {w.proc.poll()}) log tail:\n{w.tail(2500)}")
    return "\n".join(lines)


class RedisServer:
    """redis-server on a free port, append-only file fsynced on every write (a killed
    broker keeps its queue); stop() is SIGKILL, start() again reloads the file."""

    def __init__(self, workdir: Path):
        self.exe = shutil.which("redis-server")
        if self.exe is None:
            pytest.skip("redis-server is not installed (scripts/setup.sh installs Debian's redis-server): "
                        "the farm's Celery back-end was not tested")
        self.dir = workdir
        self.dir.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        self.proc: subprocess.Popen | None = None
        self.started_once = False

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> "RedisServer":
        self.proc = subprocess.Popen(
            [self.exe, "--port", str(self.port), "--bind", "127.0.0.1", "--dir", str(self.dir),
             "--appendonly", "yes", "--appendfsync", "always", "--save", "", "--daemonize", "no",
             "--protected-mode", "no", "--logfile", str(self.dir / "redis.log")],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            wait_for(self.ping, 20, f"redis-server on port {self.port}")
        except AssertionError:
            self.stop()
            log = (self.dir / "redis.log").read_text()[-1000:] if (self.dir / "redis.log").exists() else ""
            if self.started_once:  # a restart inside a test that failed is the test's failure
                raise AssertionError(f"redis-server did not come back on port {self.port}: {log}") from None
            pytest.skip(f"redis-server could not be started: {log}")
        self.started_once = True
        return self

    def ping(self) -> bool:
        import redis

        if self.proc is not None and self.proc.poll() is not None:
            return False
        try:
            return bool(redis.Redis(port=self.port, socket_timeout=0.5, socket_connect_timeout=0.5).ping())
        except redis.RedisError:
            return False

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)
        self.proc = None


class FarmWorker:
    """`station worker --backend celery` in a subprocess."""

    def __init__(self, name: str, queue_url: str, storage: list[str], log_dir: Path, stages: str | None = None,
                 env: dict | None = None):
        self.name = name
        cmd = [sys.executable, "-m", "station.cli", "worker", "--backend", "celery", "--queue", queue_url,
               "--worker-id", name]
        for s in storage:
            cmd += ["--storage", s]
        if stages:
            cmd += ["--stages", stages]
        self.log = log_dir / f"{name.replace('@', '_')}.log"
        e = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), str(HERE)]), PYTHONUNBUFFERED="1")
        e.update(env or {})
        self._fh = open(self.log, "wb")
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=e, stdout=self._fh, stderr=subprocess.STDOUT)

    def wait_ready(self, app, timeout_s: float = 60) -> "FarmWorker":
        def up():
            if self.proc.poll() is not None:
                raise AssertionError(f"worker {self.name} exited {self.proc.returncode}:\n{self.tail()}")
            try:
                return any(self.name in r for r in app.control.ping(destination=[self.name], timeout=0.3) or [])
            except Exception:
                return False
        wait_for(up, timeout_s, f"worker {self.name} to answer")
        return self

    def tail(self, n: int = 3000) -> str:
        return self.log.read_text(errors="replace")[-n:]

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.kill()
        self._fh.close()
