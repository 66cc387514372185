"""Crashes and full disks: a real daemon process SIGKILLed mid-scan and restarted, a
SIGTERM mid-scan, and the data directory on a tiny tmpfs that fills up mid-scan."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from station.control import query_status
from station.scan.folder import ScanFolder, find_interrupted
from station.scan.manifest import sha256_file

from e2e_rig import PROFILE, REPO, STATION, wait_for
from station.bench.process import station_file_for


def _small_station(tmp_path: Path) -> Path:
    """The station binned to 160 x 115 (these tests are about crashes, not images)."""
    out = station_file_for(STATION, (160, 115), tmp_path / "station-small.yaml")
    doc = yaml.safe_load(out.read_text())
    doc["station"]["turntable"]["timeout_s"] = 1.0  # a loaded CI machine (e2e_rig.patient)
    out.write_text(yaml.safe_dump(doc))
    return out


def _fixed_settle_profile(tmp_path: Path) -> Path:
    """The profile with a fixed settle delay: one frame per camera and view instead of the
    adaptive settle's ten or so (settling is tested in tests/test_settle.py and the rig's
    full scan)."""
    doc = yaml.safe_load(PROFILE.read_text())
    doc["profile"].setdefault("settle", {}).update(mode="fixed", fixed_delay_s=0.5)
    out = tmp_path / "profile-fixed-settle.yaml"
    out.write_text(yaml.safe_dump(doc))
    return out


def _station(*args: str, **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop("NOTIFY_SOCKET", None)
    return subprocess.Popen([sys.executable, "-m", "station.cli", *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw)


def _only_scan(data: Path) -> Path:
    scans = [p for p in (data / "scans").iterdir() if not p.name.startswith(".")]
    assert len(scans) == 1, scans
    return scans[0]


def _listed(folder: ScanFolder) -> dict[str, str]:
    out = {}
    for rec in folder.manifest():
        f = folder.path / rec["image"]
        assert f.is_file() and sha256_file(f) == rec["sha256"], rec["image"]
        out[rec["image"]] = rec["sha256"]
    return out


def test_daemon_killed_mid_scan_is_found_and_resumed(tmp_path):
    station, profile = _small_station(tmp_path), _fixed_settle_profile(tmp_path)
    data = tmp_path / "data"
    p = _station("scan", "--sim", "--station", str(station), "--profile", str(profile), "--out", str(data),
                 "--views", "6", "--plant-id", "P77", "--seed", "2", "--settle-width", "160")
    try:
        def some_views():
            scans = data / "scans"
            if not scans.is_dir():
                return False
            dirs = [d for d in scans.iterdir() if not d.name.startswith(".")]
            return dirs and len(ScanFolder(dirs[0]).manifest()) >= 5
        wait_for(some_views, 300, "a few views written")  # generous: a loaded CI machine
        p.send_signal(signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
    scan = _only_scan(data)
    folder = ScanFolder.open(scan)
    assert folder.status()["status"] == "scanning"  # the crash left it as it was
    before = _listed(folder)
    assert 5 <= len(before) < 12
    assert [f.path for f in find_interrupted(data)] == [scan]

    sock = tmp_path / "station.sock"
    d = _station("run", "--sim", "--station", str(station), "--profile", str(profile), "--data-dir", str(data),
                 "--resume-policy", "resume", "--socket", str(sock), "--views", "6", "--seed", "2", "--settle-width", "160")
    try:
        wait_for(lambda: ScanFolder(scan).status()["status"] == "complete", 300, "the resumed scan to complete")
        st = wait_for(lambda: (s := _status_or_none(sock)) and s["state"] == "idle" and s, 20,
                      "the daemon idle again (status socket)")
        assert st["last_status"] == "complete" and st["last_scan"] == scan.name
        assert oct(sock.stat().st_mode & 0o777) == "0o600"
        d.send_signal(signal.SIGTERM)
        out, _ = d.communicate(timeout=30)
    finally:
        if d.poll() is None:
            d.kill()
    assert d.returncode == 0, out
    after = _listed(ScanFolder(scan))
    assert len(after) == 12
    assert all(after[k] == v for k, v in before.items())  # every image written before the kill, unchanged
    events = [e["event"] for e in ScanFolder(scan).events()]
    assert "resume" in events


def _status_or_none(sock: Path):
    try:
        return query_status(sock)
    except Exception:  # noqa: BLE001 - not up yet
        return None


def test_sigterm_mid_scan_checkpoints_and_exits_cleanly(tmp_path):
    station, profile = _small_station(tmp_path), _fixed_settle_profile(tmp_path)
    data = tmp_path / "data"
    p = _station("scan", "--sim", "--station", str(station), "--profile", str(profile), "--out", str(data),
                 "--views", "6", "--settle-width", "160")
    try:
        wait_for(lambda: (data / "scans").is_dir() and any(
            len(ScanFolder(d).manifest()) >= 4 for d in (data / "scans").iterdir() if not d.name.startswith(".")),
            300, "views written")
        p.send_signal(signal.SIGTERM)
        out, _ = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 1, out  # not complete, but a clean exit (no traceback)
    assert "Traceback" not in out
    folder = ScanFolder.open(_only_scan(data))
    assert folder.status()["status"] == "scanning"  # resumable
    listed = _listed(folder)
    views = {int(k.split("view_")[1][:3]) for k in listed}
    assert len(listed) == 2 * len(views)  # the current view was finished for both cameras
    cp = [e for e in folder.events() if e["event"] == "checkpoint"]
    assert cp and cp[0]["next_view"] == max(views) + 1


@pytest.fixture
def tiny_disk(tmp_path):
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1200k", "tmpfs", str(mnt)], capture_output=True, text=True)
    assert r.returncode == 0, f"cannot mount a tmpfs (the e2e tests run as root): {r.stderr}"
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_disk_filling_up_stops_the_scan_clearly(rig_factory, tiny_disk):
    rig = rig_factory(views=72, data_dir=tiny_disk / "data", size=(320, 229))  # the tmpfs fills at this size
    rig.panel.type_digits("31")
    rig.panel.press("start")
    lcd = rig.wait_lcd("FAULT", timeout_s=120)
    assert "disk full" in lcd.lower()
    scan = _only_scan(tiny_disk / "data")
    folder = ScanFolder.open(scan)
    doc = folder.status()
    assert doc["status"] == "failed" and doc["reason"] == "disk full" and "disk full" in doc["message"]
    listed = _listed(folder)
    assert 2 <= len(listed) < 144
    assert not any(rig.sim.turntable.lights)
    assert not rig.sim.turntable.motion.is_moving(rig.clock.now())
    rig.panel.press("ok")
    rig.wait_lcd("Ready")
