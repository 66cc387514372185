"""The SQLite registry: schema versioning, WAL, scans mirrored from scan.json, typed errors."""

from __future__ import annotations

import sqlite3
import threading
import time

import pytest

from station.config import load_profile, load_station
from station.queue import JobQueue
from station.registry import SCHEMA_VERSION, Registry, RegistryError, db_path, default_data_dir
from station.scan.folder import ScanFolder

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


@pytest.fixture
def scan(tmp_path):
    st = load_station(ROOT / "profiles/station-sim.yaml")
    pr = load_profile(ROOT / "profiles/massoniana-1y.yaml")

    def make(plant):
        return ScanFolder.create(tmp_path, plant, pr, st, {}, time.time(), 2, ["front"])
    return make


def test_schema_is_versioned_and_wal(tmp_path):
    reg = Registry(tmp_path)
    assert reg.path == tmp_path / "station.sqlite3" == db_path(tmp_path)
    c = sqlite3.connect(reg.path)
    assert c.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    assert c.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    tables = {r[0] for r in c.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert {"scans", "jobs"} <= tables
    c.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    c.close()
    with pytest.raises(RegistryError, match="newer than this station software"):
        Registry(tmp_path)


def test_a_data_dir_that_does_not_exist_yet(tmp_path):
    reg = Registry(tmp_path / "fresh" / "station-data")
    assert reg.path == tmp_path / "fresh/station-data/station.sqlite3" and reg.path.is_file()


def test_garbage_database_file_is_a_typed_error(tmp_path):
    bad = tmp_path / "station.sqlite3"
    bad.write_bytes(b"this is not a database" * 100)
    with pytest.raises(RegistryError, match=r"station\.sqlite3: cannot open"):
        Registry(bad)


def test_register_update_and_list(tmp_path, scan):
    reg = Registry(tmp_path)
    a, b = scan("A"), scan("B")
    reg.register_scan(a)
    reg.register_scan(b)
    reg.register_scan(a)  # idempotent
    assert [s["scan_id"] for s in reg.scans()] == [a.scan_id, b.scan_id]
    a.set_status("complete")
    reg.register_scan(a)  # refresh from scan.json
    reg.update_scan(b.scan_id, "incomplete")
    by_id = {s["scan_id"]: s for s in reg.scans()}
    assert by_id[a.scan_id]["status"] == "complete" and by_id[a.scan_id]["ended_at"] is not None
    assert by_id[b.scan_id]["status"] == "incomplete" and by_id[a.scan_id]["cameras"] == ["front"]
    with pytest.raises(KeyError, match="not registered"):
        reg.update_scan("nope", "complete")
    # the processing job's status shows next to the scan
    JobQueue(tmp_path).enqueue(a.path)
    assert reg.scan(a.scan_id)["job_status"] == "queued" and reg.scan(b.scan_id)["job_status"] is None


def test_sync_rebuilds_from_folders(tmp_path, scan):
    scan("A"), scan("B")
    (tmp_path / "scans" / "junk").mkdir()
    reg = Registry(tmp_path / "other.sqlite3")
    assert reg.sync(tmp_path) == 2 and len(reg.scans()) == 2


def test_each_thread_gets_its_own_connection(tmp_path, scan):
    reg = Registry(tmp_path)
    folders = [scan(f"T{i}") for i in range(8)]
    errors = []

    def work(f):
        try:
            reg.register_scan(f)
        except Exception as e:  # collected and asserted below
            errors.append(e)
    threads = [threading.Thread(target=work, args=(f,)) for f in folders]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == [] and len(reg.scans()) == 8


def test_default_data_dir_follows_systemd(monkeypatch):
    monkeypatch.setenv("STATE_DIRECTORY", "/var/lib/station")
    assert str(default_data_dir()) == "/var/lib/station"
    monkeypatch.delenv("STATE_DIRECTORY")
    assert str(default_data_dir()) == "station-data"


def test_a_failed_job_shows_on_the_panel_in_few_words(tmp_path, scan):
    from station.panel_ui import PanelUI
    from station.registry import panel_reason

    assert panel_reason("stage reconstruction: quality check failed: stem too sparse: 0.8 points/mm < 3.0 "
                        "between 5 and 45 mm above the rim; mask IoU 0.61 < 0.75") == "QC: stem too sparse"
    assert panel_reason("stage reconstruction: pot not found: no rim in 90 samples") == "pot not found"
    assert panel_reason("cannot open the scan: scan.json missing") == "cannot open the scan"
    reg = Registry(tmp_path)
    a = scan("P3")
    a.set_status("complete")
    reg.register_scan(a)
    q = JobQueue(tmp_path)
    q.enqueue(a.path)
    job = q.claim("w1", 60.0)
    q.fail(job.id, "w1", "stage reconstruction: quality check failed: stem too sparse: 0.8 points/mm < 3.0",
           retry=False)
    assert reg.last_result()["text"] == "not graded: QC: stem too sparse"
    ui = PanelUI(None)
    ui.show_idle()
    ui.poll_last_result(lambda: Registry(tmp_path), now=0.0)
    assert ui.render()[2:4] == ["Last P3: not graded:", "QC: stem too sparse"]
