"""The worker and its stages: real scans, real subprocesses, a SIGKILL mid-job."""

from __future__ import annotations

import dataclasses

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from station.config import load_profile, load_station
from station.queue import JobQueue
from station.registry import Registry
from station.scan.folder import ScanFolder
from station.stages import STAGES, Stage, StageFailed, run_stages
from station.worker import run_worker

ROOT = Path(__file__).resolve().parents[1]
VIEWS = 8


@pytest.fixture
def scan(tmp_path):
    st = load_station(ROOT / "profiles/station-sim.yaml")
    pr = load_profile(ROOT / "profiles/massoniana-1y.yaml")
    # noise images with no calibration: the reconstruction must refuse them at once (no SfM)
    pr = dataclasses.replace(pr, reconstruct=dataclasses.replace(pr.reconstruct, sfm="never"))

    def make(views=VIEWS, written=None, status="complete", plant="W1"):
        f = ScanFolder.create(tmp_path, plant, pr, st, {}, time.time(), views, ["front", "oblique"])
        rng = np.random.default_rng(3)
        for v in range(views if written is None else written):
            for c in ("front", "oblique"):
                f.write_view(c, v, v * 5.0, rng.integers(0, 256, (36, 48, 3), dtype=np.uint8), {})
        f.set_status(status)
        Registry(tmp_path).register_scan(f)
        return f
    return make


def _station(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "station.cli", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=120)


def test_station_worker_once_processes_a_complete_scan(tmp_path, scan):
    f = scan()
    jid = JobQueue(tmp_path).enqueue(f.path)
    r = _station("worker", "--data-dir", str(tmp_path), "--once")
    assert r.returncode == 0, r.stderr
    assert "took 1 job" in r.stdout and "failed 1" in r.stdout
    job = JobQueue(tmp_path).job(jid)
    # verify and the contact sheet run; the reconstruction refuses an uncalibrated scan without SfM,
    # for good (no retry), and says what to do
    assert job["status"] == "failed" and job["finished_stages"] == ["verify", "contact_sheet"]
    assert job["attempts"] == 1 and "stage reconstruction" in job["last_error"]
    assert "station calibrate" in job["last_error"]
    assert {"verify", "contact_sheet"} <= set(job["timings"]) and job["timings"]["verify"]["wall_s"] > 0
    v = json.loads((f.path / "stages/verify.json").read_text())
    assert v["status"] == "ok" and v["counts"]["ok"] == 2 * VIEWS and v["counts"]["problems"] == 0
    cs = json.loads((f.path / "stages/contact_sheet.json").read_text())
    assert cs["counts"]["tiles"] == 2 * VIEWS and cs["counts"]["missing"] == 0
    sheet = cv2.imread(str(f.path / "stages/contact_sheet.png"))
    assert sheet.shape[1] == cs["size"]["width"] and sheet.shape[0] == cs["size"]["height"]
    assert sheet.std() > 10  # the thumbnails are there, not a blank page
    assert Registry(tmp_path).scan(f.scan_id)["job_status"] == "failed"


def test_corrupt_image_fails_the_job_for_good_and_says_which(tmp_path, scan):
    f = scan()
    bad = f.path / "images/oblique/view_003.png"
    bad.write_bytes(bad.read_bytes()[:-40])
    jid = JobQueue(tmp_path).enqueue(f.path)
    assert run_worker(tmp_path, "w", once=True) == 1
    job = JobQueue(tmp_path).job(jid)
    assert job["status"] == "failed" and job["attempts"] == 1
    assert "stage verify" in job["last_error"] and "view_003.png" in job["last_error"]
    v = json.loads((f.path / "stages/verify.json").read_text())
    assert v["status"] == "failed"
    assert [(p["camera"], p["view"]) for p in v["problems"]] == [("oblique", 3)]
    assert "sha256" in v["problems"][0]["problem"]


def test_incomplete_scan_verifies_with_missing_views_reported(tmp_path, scan):
    f = scan(views=VIEWS, written=5, status="incomplete")
    (rec_v, rec_c) = run_stages(f, only=["verify", "contact_sheet"])
    assert rec_v["counts"]["missing"] == 6 and rec_v["counts"]["problems"] == 0
    assert rec_c["counts"]["missing"] == 6 and rec_c["counts"]["tiles"] == 10
    g = scan(views=VIEWS, written=5, status="complete", plant="W2")
    with pytest.raises(StageFailed, match="missing from a scan marked complete"):
        run_stages(g, only=["verify", "contact_sheet"])


def test_unexpected_error_is_retried_and_recorded(tmp_path, scan):
    f = scan()
    calls = []

    def flaky(ctx):
        calls.append(1)
        if len(calls) == 1:
            raise OSError(5, "Input/output error")
        return {"counts": {"calls": len(calls)}}
    stages = {**STAGES, "flaky": Stage("flaky", flaky)}
    q = JobQueue(tmp_path)
    jid = q.enqueue(f.path, stages=["verify", "flaky"])
    run_worker(tmp_path, "w", once=True, stages=stages, retry_delay_s=30.0)
    job = q.job(jid)
    assert job["status"] == "queued" and "flaky: OSError" in job["last_error"]
    assert job["finished_stages"] == ["verify"] and job["not_before"] > time.time() + 20
    assert run_worker(tmp_path, "w", once=True, stages=stages) == 0  # backing off: nothing ready
    q.conn.execute("UPDATE jobs SET not_before = 0")  # the 30 s pass
    run_worker(tmp_path, "w", once=True, stages=stages)
    job = q.job(jid)
    assert job["status"] == "done" and job["attempts"] == 2 and len(calls) == 2


def test_stop_between_stages_gives_the_job_back(tmp_path, scan):
    f = scan()
    stop = threading.Event()

    def stopper(ctx):
        stop.set()  # SIGTERM arrives while this stage runs
        return {}
    stages = {"verify": STAGES["verify"], "stopper": Stage("stopper", stopper),
              "contact_sheet": STAGES["contact_sheet"]}
    jid = JobQueue(tmp_path).enqueue(f.path)
    run_worker(tmp_path, "w", stop_event=stop, stages=stages)
    job = JobQueue(tmp_path).job(jid)
    assert job["status"] == "queued" and job["attempts"] == 0
    assert job["finished_stages"] == ["verify", "stopper"]
    assert not (f.path / "stages/contact_sheet.png").exists()


HOLD_WORKER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from station.stages import STAGES, Stage
    from station.worker import run_worker

    def hold(ctx):
        (ctx.out_dir / "hold-started").write_text(str(time.time()))
        time.sleep(60)  # killed in here
        return {}

    stages = {"verify": STAGES["verify"], "hold": Stage("hold", hold),
              "contact_sheet": STAGES["contact_sheet"]}
    run_worker(Path(sys.argv[1]), "doomed", once=True, lease_s=1.0, stages=stages)
""")


def test_worker_killed_mid_job_is_retried_from_its_last_finished_stage(tmp_path, scan):
    f = scan()
    jid = JobQueue(tmp_path).enqueue(f.path, stages=["verify", "hold", "contact_sheet"])
    proc = subprocess.Popen([sys.executable, "-c", HOLD_WORKER, str(tmp_path)], cwd=ROOT)
    marker = f.path / "stages/hold-started"
    deadline = time.monotonic() + 60
    while not marker.exists():
        assert proc.poll() is None and time.monotonic() < deadline, "worker did not reach the hold stage"
        time.sleep(0.02)
    time.sleep(0.5)  # at least one heartbeat renewed the lease
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    q = JobQueue(tmp_path)
    job = q.job(jid)
    assert job["status"] == "running" and job["worker_id"] == "doomed" and job["finished_stages"] == ["verify"]
    verify_before = (f.path / "stages/verify.json").read_text()
    assert q.claim("early", 5) is None  # the lease has not run out yet

    time.sleep(max(0.0, job["lease_until"] - time.time()) + 0.05)
    held = []
    stages = {"verify": STAGES["verify"], "hold": Stage("hold", lambda ctx: held.append(1) or {}),
              "contact_sheet": STAGES["contact_sheet"]}
    assert run_worker(tmp_path, "rescuer", once=True, lease_s=5.0, stages=stages) == 1
    job = q.job(jid)
    assert job["status"] == "done" and job["attempts"] == 2 and job["worker_id"] == "rescuer"
    assert "lease expired: worker doomed" in job["errors"][0]["error"]
    assert held == [1] and (f.path / "stages/verify.json").read_text() == verify_before  # verify skipped
    assert job["timings"]["verify"]["worker"] == "doomed" and job["timings"]["hold"]["worker"] == "rescuer"
    assert (f.path / "stages/contact_sheet.png").exists()


def test_station_process_reruns_from_a_stage(tmp_path, scan):
    f = scan()
    r = _station("process", str(f.path), "--only", "verify", "--only", "contact_sheet")
    assert r.returncode == 0, r.stderr
    assert "verify: ok" in r.stdout and "contact_sheet: ok" in r.stdout
    verify_before = (f.path / "stages/verify.json").read_text()
    sheet_before = json.loads((f.path / "stages/contact_sheet.json").read_text())["started_at"]
    r = _station("process", str(f.path), "--from", "contact_sheet")
    assert r.returncode == 1  # the reconstruction after it refuses the uncalibrated noise scan
    assert "verify" not in r.stdout and "contact_sheet: ok" in r.stdout
    assert "reconstruction: FAILED" in r.stderr and "station calibrate" in r.stderr
    assert (f.path / "stages/verify.json").read_text() == verify_before
    assert json.loads((f.path / "stages/contact_sheet.json").read_text())["started_at"] > sheet_before
    r = _station("process", str(tmp_path))
    assert r.returncode == 2 and "scan.json: missing" in r.stderr
    (f.path / "images/front/view_000.png").unlink()
    r = _station("process", str(f.path))
    assert r.returncode == 1 and "image file missing" in r.stderr
