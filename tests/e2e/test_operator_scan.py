"""End to end through the simulated devices; the operator acts only on the panel."""

from __future__ import annotations

import json

from firmware_sim.faults import Fault
from station.registry import Registry
from station.queue import JobQueue
from station.scan.folder import ScanFolder
from station.scan.manifest import sha256_file

from e2e_rig import SIZE, slow_profile, wait_for


def _scan_dirs(data_dir):
    return sorted(p for p in (data_dir / "scans").iterdir() if not p.name.startswith("."))


def _images_listed_and_intact(folder: ScanFolder) -> set[tuple[str, int]]:
    seen = set()
    for rec in folder.manifest():
        f = folder.path / rec["image"]
        assert f.is_file(), f"listed image missing: {rec['image']}"
        assert sha256_file(f) == rec["sha256"], f"hash mismatch: {rec['image']}"
        seen.add((rec["camera"], rec["view"]))
    return seen


def test_full_scan_with_plant_id(rig_factory):
    rig = rig_factory(views=6)
    rig.panel.type_digits("0042")
    rig.wait_lcd("Plant ID: P0042_")
    rig.panel.press("start")
    rig.wait_lcd("Scan P0042", "WARN camera front")  # no calibration: said on the panel during the scan
    rig.wait_lcd("Scan complete", "P0042 6/6 views", "queued job")
    [scan] = _scan_dirs(rig.data_dir)
    folder = ScanFolder.open(scan)
    doc = folder.status()
    assert doc["status"] == "complete" and doc["plant_id"] == "P0042" and doc["views"] == 6
    assert doc["ended_at"] >= doc["started_at"]
    assert _images_listed_and_intact(folder) == {(c, v) for c in ("front", "oblique") for v in range(6)}
    for rec in folder.manifest():
        assert abs(rec["encoder_deg"] - rec["angle_deg"]) < 0.06, rec
        assert rec["angle_deg"] == rec["view"] * 5.0
        assert rec["settle_time_s"] > 0 and rec["residual_motion_px"] < 0.3 or rec["settle_warning"]
        assert (rec["width"], rec["height"]) == SIZE
    # handed over: registered and queued, never reconstructed here
    assert [s["status"] for s in Registry(rig.data_dir).scans()] == ["complete"]
    jobs = JobQueue(rig.data_dir).jobs()
    assert len(jobs) == 1 and jobs[0]["status"] == "queued"  # no worker here: nobody took it
    assert not (scan / "stages").exists()
    # no calibration in this data directory: warned, and recorded with the scan
    cal = json.loads((scan / "calibration.json").read_text())
    assert cal["cameras"] == {"front": {"id": None}, "oblique": {"id": None}}
    assert any("front: no calibration" in w for w in cal["warnings"])
    assert doc["calibration"]["warnings"] == cal["warnings"]
    # lights safe after the scan
    assert not any(rig.sim.turntable.lights)


def test_stop_mid_scan(rig_factory):
    rig = rig_factory(views=12)
    rig.panel.type_digits("7")
    rig.panel.press("start")
    rig.wait_lcd("view 4/12")
    rig.panel.press("stop")
    rig.wait_lcd("Scan stopped", "marked incomplete")
    [scan] = _scan_dirs(rig.data_dir)
    folder = ScanFolder.open(scan)
    assert folder.status()["status"] == "incomplete"
    got = _images_listed_and_intact(folder)
    assert 3 <= len({v for _, v in got}) < 12
    assert not rig.sim.turntable.motion.is_moving(rig.clock.now())
    assert not any(rig.sim.turntable.lights)
    assert rig.daemon.machine.state == "idle"


def test_estop_mid_move_reaches_the_wire_before_the_next_poll(rig_factory):
    rig = rig_factory(views=6, profile=slow_profile())
    tt = rig.sim.turntable
    rig.panel.type_digits("9")
    rig.panel.press("start")
    rig.wait_lcd("view 3/6")
    wait_for(lambda: tt.motion.is_moving(rig.clock.now()), 60, "a move in progress")
    rig.panel.press("estop")
    # the panel redraws line by line: wait for the whole e-stop screen, not its first line
    rig.wait_lcd("E-STOP", "OK=acknowledge")
    seen_at = rig.daemon.stop_key_at
    assert seen_at is not None
    after = [e for e in list(tt.wire_log) if e.wall_s >= seen_at]
    assert after and after[0].command == "ESTOP", [(e.function, e.command) for e in after[:5]]
    assert not tt.motion.is_moving(rig.clock.now())
    assert not any(tt.lights)
    # acknowledged -> re-homed -> the unfinished scan is offered and resumed
    rig.panel.press("ok")
    rig.wait_lcd("Unfinished scan")
    rig.panel.press("ok")
    rig.wait_lcd("Scan complete")
    [scan] = _scan_dirs(rig.data_dir)
    folder = ScanFolder.open(scan)
    assert folder.status()["status"] == "complete"
    assert len(_images_listed_and_intact(folder)) == 12
    events = [e["event"] for e in folder.events()]
    assert "estop" in events and "resume" in events


def test_fault_during_scan_shown_acknowledged_resumed(rig_factory):
    rig = rig_factory(views=8)
    tt = rig.sim.turntable
    rig.panel.type_digits("55")
    rig.panel.press("start")
    rig.wait_lcd("view 3/8")
    tt.faults.arm(Fault.STALL, times=1, value=2.0)
    lcd = rig.wait_lcd("FAULT")
    assert "stall" in lcd.lower() and "OK=acknowledge" in lcd
    wait_for(lambda: rig.panel.led == "red", 10, "the red LED")  # its own frame, after the lines
    assert rig.daemon.machine.state == "fault"
    # nothing but OK leaves the fault screen; a start is refused in words
    rig.panel.press("back")
    rig.panel.press("start")
    rig.wait_lcd("cannot start a scan")
    assert "FAULT" in rig.lcd() and rig.daemon.machine.state == "fault"
    [scan] = _scan_dirs(rig.data_dir)
    before = {r["image"]: r["sha256"] for r in ScanFolder(scan).manifest()}
    rig.panel.press("ok")
    rig.wait_lcd("Unfinished scan")
    rig.panel.press("ok")
    rig.wait_lcd("Scan complete")
    folder = ScanFolder.open(scan)
    assert folder.status()["status"] == "complete"
    after = _images_listed_and_intact(folder)
    assert after == {(c, v) for c in ("front", "oblique") for v in range(8)}
    now = {r["image"]: r["sha256"] for r in folder.manifest()}
    assert all(now[k] == v for k, v in before.items())  # nothing captured before was redone
    ev = folder.events()
    faults = [e for e in ev if e["event"] == "fault"]
    assert faults and "stall" in faults[0]["message"].lower()
    assert json.loads((scan / "scan.json").read_text())["resumes"] == 1


def test_worker_killed_mid_job_is_retried(rig_factory):
    import os
    import signal
    import subprocess
    import sys

    from e2e_rig import REPO

    import dataclasses

    from station.config import load_profile
    from e2e_rig import PROFILE

    # the rig has no calibration: without SfM the reconstruction refuses the scan at once, for good
    prof = load_profile(PROFILE)
    prof = dataclasses.replace(prof, reconstruct=dataclasses.replace(prof.reconstruct, sfm="never"))
    rig = rig_factory(views=4, profile=prof)  # the stages' work is not the point: few views
    rig.panel.type_digits("8")
    rig.panel.press("start")
    rig.wait_lcd("Scan complete")
    data = rig.data_dir
    q = JobQueue(data)
    [job] = q.jobs()
    env = dict(os.environ)
    cmd = [sys.executable, "-m", "station.cli", "worker", "--data-dir", str(data), "--poll", "0.02"]
    w = subprocess.Popen(cmd + ["--lease", "1"], cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    try:
        wait_for(lambda: q.job(job["id"])["status"] == "running", 60, "the worker to take the job")
        w.send_signal(signal.SIGKILL)
        w.wait(10)
    finally:
        if w.poll() is None:
            w.kill()
    killed = q.job(job["id"])
    assert killed["status"] == "running" and killed["attempts"] == 1  # died holding the lease
    # `--once` exits when nothing is ready: rerun it until the dead worker's lease has run out
    def retried():
        r = subprocess.run(cmd + ["--once", "--lease", "30"], cwd=REPO, env=env, capture_output=True, timeout=120)
        assert r.returncode == 0, r.stderr
        return q.job(job["id"])["status"] in ("done", "failed")
    wait_for(retried, 60, "the job retried to its end")
    final = q.job(job["id"])
    assert final["attempts"] == 2 and final["status"] == "failed"
    assert final["finished_stages"] == ["verify", "contact_sheet"] and "stage reconstruction" in final["last_error"]
    scan = ScanFolder.open(_scan_dirs(data)[0]).path
    verify = json.loads((scan / "stages" / "verify.json").read_text())
    assert (scan / "stages" / "contact_sheet.png").is_file()
    assert verify["counts"]["ok"] == verify["counts"]["expected"] == 8 and verify["problems"] == []
