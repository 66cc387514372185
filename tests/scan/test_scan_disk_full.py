"""The disk filling up mid-scan: a real full file system (a small tmpfs, mounted as root).

Where mounting is refused the tests are skipped with the reason in the summary; a
simulated ENOSPC would test our error paths but not the kernel's, so it is not offered
as a substitute.
"""

from __future__ import annotations

import errno
import os

import cv2
import numpy as np
import pytest

from station.queue import JobQueue
from station.registry import Registry
from station.scan.folder import RESERVE_NAME, ScanWriteError, find_interrupted
from station.scan.manifest import latest, sha256_file
from station.scan.resume import recover


def _intact(folder) -> set[tuple[str, int]]:
    """(camera, view) of every listed image, asserting each is whole: hash and decode."""
    out = set()
    for key, rec in latest(folder.manifest()).items():
        f = folder.path / rec["image"]
        assert sha256_file(f) == rec["sha256"], rec["image"]
        assert cv2.imread(str(f)) is not None, rec["image"]
        out.add(key)
    return out


def _temps(folder) -> list:
    return [p for p in folder.path.rglob(".*") if ".tmp-" in p.name]


def test_write_view_on_a_full_disk_raises_and_keeps_what_was_written(tmpfs, make_scan, tmp_path):
    mnt = tmpfs(tmp_path / "small", "1m")
    f = make_scan(views=72, cameras=("front",), data_dir=mnt)
    rng = np.random.default_rng(7)
    written = []
    with pytest.raises(ScanWriteError) as ei:
        for v in range(72):
            # incompressible 100x100 views (~30 kB each): the 1 MiB disk holds ~25 of them
            f.write_view("front", v, v * 5.0, rng.integers(0, 256, (100, 100, 3), dtype=np.uint8), {})
            written.append(v)
    err = ei.value
    assert err.errno == errno.ENOSPC
    msg = str(err)
    assert "disk full" in msg and f.path.name in msg and "intact" in msg, msg
    assert f"view_{len(written):03d}.png" in msg or "manifest.jsonl" in msg, msg
    assert 5 <= len(written) < 72
    # every image written before is intact, listed and hash-matches; no temp files remain
    assert _intact(f) == {("front", v) for v in written} == f.captured()
    assert not _temps(f)
    assert not (f.path / RESERVE_NAME).exists()  # released by the failing write, for the final status
    assert recover(f).first_missing_view == len(written)


def test_daemon_on_a_full_disk_ends_the_scan_failed(tmpfs, sim_daemon, tmp_path):
    """issue 13 defect 2: the daemon closed the scan "incomplete" (reason "write failed");
    docs/scan-format.md says a disk-full scan ends "failed". The daemon runs a real scan
    into a tmpfs; once the scan folder (and its reserve) exists, the test fills the disk
    but for room for about one view."""
    data = tmp_path / "data"
    scans = tmpfs(data / "scans", "2m")  # the registry and queue stay on the big disk
    daemon = sim_daemon(data, views=8)
    daemon.start_up()
    ballast = scans / ".ballast"

    def fill(done, views, phase):
        if done == 0 and phase == "rotating" and not ballast.exists():
            st = os.statvfs(scans)
            keep = 40 * 1024
            fd = os.open(ballast, os.O_WRONLY | os.O_CREAT, 0o600)
            try:
                os.posix_fallocate(fd, 0, st.f_bavail * st.f_frsize - keep)
            finally:
                os.close(fd)

    daemon.on_progress = fill
    outcome = daemon.scan("P31")
    folder = outcome.folder
    assert ballast.exists(), "the disk was never filled"
    doc = folder.status()
    assert outcome.status == "failed" and doc["status"] == "failed", doc
    assert doc["reason"] == "disk full" and "disk full" in doc["message"] and doc["ended_at"], doc
    have = _intact(folder)
    assert 1 <= len(have) < 16 and doc["captured"] == len(have)
    assert have == {(c, v) for c, v in have if v < max(v for _, v in have) + 1}
    assert all((c, v) in have for c in ("front", "oblique") for v in range(max(v for _, v in have)))
    assert not _temps(folder) and not (folder.path / RESERVE_NAME).exists()
    # the operator is told after the folder says so; the registry says so too; nothing is queued
    assert daemon.machine.state == "fault"
    lcd = " ".join(daemon.ui.render()).lower()
    assert "fault" in lcd and "disk full" in lcd and "failed" in lcd, lcd
    assert Registry(data).scan(folder.path.name)["status"] == "failed"
    assert JobQueue(data).jobs() == []
    # a failed scan is closed: nobody offers to resume it, even with room again
    ballast.unlink()
    assert find_interrupted(data) == []
