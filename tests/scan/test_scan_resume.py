"""Crash / power-loss recovery: temp files, torn manifest lines, unlisted images, a real SIGKILL."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import cv2

from station.scan.folder import find_interrupted
from station.scan.manifest import sha256_file
from station.scan.resume import begin_resume, cleanup_staging, close_incomplete, recover, survey


def _write(f, view_image, views, cameras=("front", "oblique")):
    for v in views:
        for c in cameras:
            f.write_view(c, v, v * 5.0, view_image(c, v), {"settle_time_s": 0.5})


def test_left_behind_temp_file_is_ignored_then_cleaned(make_scan, view_image):
    f = make_scan(views=4)
    _write(f, view_image, [0])
    # a write killed before its rename leaves a temp file next to where the image goes
    tmp = f.path / "images/front/.view_001.png.tmp-4242"
    tmp.write_bytes(b"\x89PNG half")
    assert f.captured() == {("front", 0), ("oblique", 0)} and f.first_missing_view() == 1
    rep = recover(f)
    assert rep.removed_temp == ["images/front/.view_001.png.tmp-4242"] and not tmp.exists()
    assert rep.first_missing_view == 1 and rep.captured == 2


def test_torn_manifest_line_is_ignored_and_cut_before_the_next_append(make_scan, view_image):
    f = make_scan(views=4)
    _write(f, view_image, [0, 1])
    with open(f.path / "manifest.jsonl", "ab") as fh:
        fh.write(b'{"camera": "front", "view": 2, "ima')  # power lost mid-append
    assert len(f.manifest()) == 4 and f.first_missing_view() == 2
    _write(f, view_image, [2, 3])  # appending after the torn tail must not glue onto it
    recs = f.manifest()
    assert len(recs) == 8 and f.first_missing_view() is None
    assert (f.path / "manifest.jsonl").read_bytes().count(b"\n") == 8


def test_image_renamed_but_not_listed_is_relisted(make_scan, view_image):
    f = make_scan(views=3)
    _write(f, view_image, [0])
    # killed between the image's rename and its manifest line
    ok, buf = cv2.imencode(".png", view_image("front", 1))
    (f.path / "images/front/view_001.png").write_bytes(buf.tobytes())
    assert ("front", 1) not in f.captured()
    rep = recover(f)
    assert rep.relisted == ["images/front/view_001.png"]
    rec = [r for r in f.manifest() if (r["camera"], r["view"]) == ("front", 1)][0]
    assert rec["recovered"] is True and rec["angle_deg"] == 5.0
    assert rec["sha256"] == sha256_file(f.path / rec["image"])
    assert ("front", 1) in f.captured() and f.first_missing_view() == 1  # oblique 1 still missing
    assert recover(f).relisted == []  # idempotent


def test_killed_writer_loses_nothing_and_the_scan_resumes(make_scan, view_image, tmp_path):
    """A real writer process SIGKILLed at a point the test picks: view 8's front image is
    in its temp file, fsynced, not yet renamed (the writer stops there and says so)."""
    views = 30
    f = make_scan(views=views)
    script = textwrap.dedent(f"""
        import os, sys, time, numpy as np
        import station.atomic
        from station.scan.folder import ScanFolder
        real_replace = os.replace
        def replace(src, dst):
            if str(dst).endswith("front/view_008.png"):
                print("TEMP", src, flush=True)
                time.sleep(120)  # killed here
            return real_replace(src, dst)
        station.atomic.os.replace = replace
        f = ScanFolder.open({str(f.path)!r})
        for v in range({views}):
            for c in ("front", "oblique"):
                rng = np.random.default_rng([v, len(c), ord(c[0])])
                f.write_view(c, v, v * 5.0, rng.integers(0, 256, (24, 32, 3), dtype=np.uint8), {{}})
            print(v, flush=True)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        lines = []
        while not (lines and lines[-1].startswith("TEMP ")):
            line = proc.stdout.readline()
            assert line, f"the writer ended before view 8: {lines}"
            lines.append(line.strip())
        temp = lines[-1].split(" ", 1)[1]
        assert os.path.isfile(temp) and lines[:-1] == [str(v) for v in range(8)]
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    before = {p.relative_to(f.path).as_posix(): p.read_bytes() for p in f.path.glob("images/*/*.png")}
    assert len(before) == 16  # views 0-7, both cameras

    (found,) = find_interrupted(tmp_path)
    assert found.path == f.path
    rep = begin_resume(found)
    assert rep.removed_temp == [os.path.relpath(temp, f.path)] and not os.path.exists(temp)
    # every image on disk is listed and matches its hash; nothing written is lost
    on_disk = {p.relative_to(f.path).as_posix() for p in f.path.glob("images/*/*.png")}
    listed = {r["image"]: r for r in f.manifest()}
    assert on_disk == set(listed) == set(before)
    assert all(sha256_file(f.path / k) == r["sha256"] for k, r in listed.items())
    assert rep.first_missing_view == 8 == min(v for _, v in f.missing())
    assert found.status()["status"] == "scanning" and found.status()["resumes"] == 1
    assert found.events()[-1]["event"] == "resume"

    # the daemon continues from the first missing view and closes the scan
    for v in range(rep.first_missing_view, views):
        for c in ("front", "oblique"):
            if (c, v) not in f.captured():
                f.write_view(c, v, v * 5.0, view_image(c, v), {})
    f.set_status("complete")
    assert f.first_missing_view() is None and find_interrupted(tmp_path) == []
    assert f.status()["captured"] == 2 * views
    assert all((f.path / k).read_bytes() == data for k, data in before.items())


def test_close_incomplete_or_complete(make_scan, view_image):
    a = make_scan(views=2, plant="A")
    _write(a, view_image, [0])
    rep = close_incomplete(a, "closed at start-up by the operator")
    assert rep.first_missing_view == 1
    assert a.status()["status"] == "incomplete" and a.status()["message"].startswith("closed")
    b = make_scan(views=1, plant="B")
    _write(b, view_image, [0])
    close_incomplete(b, "crash after the last view")
    assert b.status()["status"] == "complete"


def test_staging_leftovers_and_unreadable_folders(tmp_path, make_scan):
    make_scan()
    (tmp_path / "scans" / ".creating-P-1-99-123").mkdir()
    (tmp_path / "scans" / "broken").mkdir()
    (tmp_path / "scans" / "broken" / "scan.json").write_text("{")
    assert cleanup_staging(tmp_path) == [".creating-P-1-99-123"]
    assert not (tmp_path / "scans" / ".creating-P-1-99-123").exists()
    ((path, why),) = survey(tmp_path)
    assert path.name == "broken" and "not valid JSON" in why
