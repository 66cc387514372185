"""The scan folder's fault table: each fault, then recovery, then the documented status.

Every case starts from a scan interrupted after a few views, injects one fault, resumes
the way the daemon does (recover, re-capture each (camera, view) that is not captured by
hash, close) and checks the end: status `complete`, every good image byte for byte as it
was, every bad one set aside under rejected/ (never deleted) and captured again, or,
when the scan is closed instead of resumed, reported in events.jsonl. The SIGKILL cases
kill a real writer process at each step of a write (the test decides where: the child
stops at that step and says so). The daemon's own resume of a corrupt view is the last
test; a full disk, which ends a scan `failed`, is in test_scan_disk_full.py.
"""

from __future__ import annotations

import json
import os
import select
import signal
import time

import cv2
import numpy as np
import pytest

from station.scan.folder import ScanFolder, find_interrupted
from station.scan.manifest import latest, sha256_file
from station.scan.resume import begin_resume, close_incomplete

VIEWS = 4
CAMS = ("front", "oblique")


def image(cam: str, view: int, take: int = 0) -> np.ndarray:
    rng = np.random.default_rng([view, len(cam), take])
    return rng.integers(0, 256, size=(24, 32, 3), dtype=np.uint8)


def png(cam: str, view: int) -> bytes:
    return cv2.imencode(".png", image(cam, view)[:, :, ::-1])[1].tobytes()


def write(f: ScanFolder, pairs) -> None:
    for c, v in pairs:
        f.write_view(c, v, v * 5.0, image(c, v), {})


def first_views(n: int):
    return [(c, v) for v in range(n) for c in CAMS]


def snapshot(f: ScanFolder) -> dict[str, bytes]:
    return {p.relative_to(f.path).as_posix(): p.read_bytes() for p in f.path.glob("images/*/*.png")}


def resume_like_the_daemon(f: ScanFolder):
    """Daemon.resume without the hardware: recover, re-capture what is not captured by
    hash from the first missing view on, then close as _hand_over does."""
    rep = begin_resume(f, "fault table")
    if rep.first_missing_view is not None:
        have = f.captured()
        write(f, [(c, v) for v in range(rep.first_missing_view, VIEWS) for c in CAMS if (c, v) not in have])
    f.set_status("complete" if not f.missing() else "incomplete")
    return rep


def assert_whole(f: ScanFolder, good: dict[str, bytes]) -> None:
    """Status complete, every view captured by hash, the good images untouched, no temp files."""
    doc = f.status()
    assert doc["status"] == "complete" and doc["captured"] == VIEWS * len(CAMS), doc
    assert f.missing() == []
    for rel, data in good.items():
        assert (f.path / rel).read_bytes() == data, f"{rel} changed"
    for rec in latest(f.manifest()).values():
        assert sha256_file(f.path / rec["image"]) == rec["sha256"]
    assert not [p for p in f.path.rglob(".*") if ".tmp-" in p.name]
    assert find_interrupted(f.path.parent.parent) == []


# ---- faults on the folder at rest (after a crash) ---------------------------------------
def corrupt(f):
    (f.path / "images/front/view_001.png").write_bytes(b"\x89PNG\r\n\x1a\n" + os.urandom(300))
    return {"rejected": ["images/front/view_001.png"]}


def swapped(f):  # a readable PNG, but not the bytes that were listed
    (f.path / "images/oblique/view_000.png").write_bytes(png("front", 2))
    return {"rejected": ["images/oblique/view_000.png"]}


def bit_flip(f):
    p = f.path / "images/front/view_002.png"
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0x01
    p.write_bytes(bytes(data))
    return {"rejected": ["images/front/view_002.png"]}


def missing(f):
    (f.path / "images/oblique/view_001.png").unlink()
    return {"lost": ["images/oblique/view_001.png"]}


def torn_line(f):
    # (oblique, 2)'s image was renamed into place; power went during its manifest append
    (f.path / "images/oblique/view_002.png").write_bytes(png("oblique", 2))
    with open(f.path / "manifest.jsonl", "ab") as fh:
        fh.write(b'{"angle_deg": 10.0, "camera": "oblique", "image": "images/obl')
    return {"torn_manifest_line": True, "relisted": ["images/oblique/view_002.png"]}


def stray_temp(f):
    (f.path / "images/front/.view_003.png.tmp-999").write_bytes(png("front", 3)[:100])
    (f.path / ".scan.json.tmp-999").write_text('{"format": 1, "sta')
    return {"removed_temp": [".scan.json.tmp-999", "images/front/.view_003.png.tmp-999"]}


def unlisted(f):
    (f.path / "images/oblique/view_002.png").write_bytes(png("oblique", 2))
    return {"relisted": ["images/oblique/view_002.png"]}


def unlisted_garbage(f):
    (f.path / "images/oblique/view_002.png").write_bytes(b"not a png")
    return {"rejected": ["images/oblique/view_002.png"]}


FAULTS = [corrupt, swapped, bit_flip, missing, torn_line, stray_temp, unlisted, unlisted_garbage]


@pytest.mark.parametrize("fault", FAULTS, ids=lambda f: f.__name__)
def test_fault_then_resume(fault, make_scan):
    f = make_scan(views=VIEWS)
    write(f, first_views(2) + [("front", 2)])  # interrupted during view 2
    before = snapshot(f)
    expect = fault(f)
    bad = set(expect.get("rejected", [])) | set(expect.get("lost", []))
    bad_bytes = {rel: (f.path / rel).read_bytes() for rel in expect.get("rejected", [])}
    listed_before = {r["image"] for r in f.manifest()}
    rep = resume_like_the_daemon(f)
    good = {rel: data for rel, data in before.items() if rel not in bad}
    assert_whole(f, good)
    # what recovery found is what the fault did, and it is journalled
    found = rep.as_dict()
    assert [r["image"] for r in found["rejected"]] == expect.get("rejected", [])
    for key in ("lost", "relisted", "removed_temp"):
        assert found[key] == expect.get(key, []), key
    assert found["torn_manifest_line"] == expect.get("torn_manifest_line", False)
    (ev,) = [e for e in f.events() if e["event"] == "resume"]
    assert ev["rejected"] == found["rejected"] and ev["lost"] == found["lost"]
    for r in found["rejected"]:  # the evidence is kept, out of images/, byte for byte
        assert r["moved_to"] == "rejected/" + r["image"] and r["problem"]
        assert (f.path / r["moved_to"]).read_bytes() == bad_bytes[r["image"]]
    # a bad view was captured again: a new manifest line (the last wins) for the new file
    for rel in bad:
        cam, view = rel.split("/")[1], int(rel[-7:-4])
        recs = [r for r in f.manifest() if (r["camera"], r["view"]) == (cam, view)]
        assert len(recs) == 1 + (rel in listed_before) and recs[-1]["sha256"] == sha256_file(f.path / rel)


def test_corrupt_image_closed_instead_of_resumed_is_reported(make_scan):
    f = make_scan(views=VIEWS)
    write(f, first_views(VIEWS))  # every view written, then the crash before the status change
    corrupt(f)
    rep = close_incomplete(f, "closed at start-up (policy close)")
    assert f.status()["status"] == "incomplete" and rep.first_missing_view == 1
    (ev,) = [e for e in f.events() if e["event"] == "closed"]
    assert ev["status"] == "incomplete" and [r["image"] for r in ev["rejected"]] == ["images/front/view_001.png"]


# ---- SIGKILL at each write step ----------------------------------------------------------
def _fd_path(fd: int) -> str:
    return os.readlink(f"/proc/self/fd/{fd}")


def _arm(step: str, say) -> None:
    """In the child: stop forever at `step` of the next write (after saying so)."""
    import station.atomic
    import station.scan.folder
    import station.scan.manifest

    real_fsync, real_replace, real_write = os.fsync, os.replace, os.write
    real_append = station.scan.folder.append_record

    def hang(msg: str):
        say(msg)
        time.sleep(120)

    def fsync(fd):
        p = _fd_path(fd)
        if step == "image temp written" and ".tmp-" in p:
            hang(p)
        if step == "manifest line written, not fsynced" and p.endswith("manifest.jsonl"):
            hang(p)
        return real_fsync(fd)

    def replace(src, dst):
        if step == "image temp fsynced" and str(dst).endswith(".png"):
            hang(str(src))
        if step == "scan.json temp fsynced" and str(dst).endswith("scan.json"):
            hang(str(src))
        return real_replace(src, dst)

    def write_(fd, data):
        if step in ("manifest line half written", "event line half written"):
            target = "manifest.jsonl" if step.startswith("manifest") else "events.jsonl"
            if _fd_path(fd).endswith(target):
                real_write(fd, bytes(data[: len(data) // 2]))
                hang(_fd_path(fd))
        return real_write(fd, data)

    def append(path, record):
        if step == "image renamed, not listed" and str(path).endswith("manifest.jsonl"):
            hang(str(path))
        return real_append(path, record)

    station.atomic.os.fsync = fsync  # the child's own os module: it is killed, never restored
    station.atomic.os.replace = replace
    station.scan.manifest.os.write = write_
    station.scan.folder.append_record = append


STEPS = {  # step -> what the writer is doing when killed (the last thing it calls)
    "image temp written": lambda f: write(f, [("front", 2)]),
    "image temp fsynced": lambda f: write(f, [("front", 2)]),
    "image renamed, not listed": lambda f: write(f, [("front", 2)]),
    "manifest line half written": lambda f: write(f, [("front", 2)]),
    "manifest line written, not fsynced": lambda f: write(f, [("front", 2)]),
    "scan.json temp fsynced": lambda f: f.set_status("scanning", message="checkpoint"),
    "event line half written": lambda f: f.append_event({"event": "checkpoint", "next_view": 2}),
}


@pytest.mark.parametrize("step", list(STEPS))
def test_sigkill_at_each_write_step(step, make_scan):
    f = make_scan(views=VIEWS)
    write(f, first_views(2))
    before = snapshot(f)
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the writer
        try:
            os.close(r)
            _arm(step, lambda msg: os.write(w, (msg + "\n").encode()))
            STEPS[step](ScanFolder.open(f.path))
            os.write(w, b"NOT STOPPED\n")
        finally:
            os._exit(0)
    os.close(w)
    try:
        with os.fdopen(r, "rb", buffering=0) as pipe:
            ready, _, _ = select.select([pipe], [], [], 30)  # the child stops at the step, then says so
            said = pipe.readline().decode().strip() if ready else ""
        assert said and said != "NOT STOPPED", f"the writer never reached {step!r}"
        on_disk = {p.relative_to(f.path).as_posix() for p in f.path.rglob("*") if p.is_file()}
    finally:
        os.kill(pid, signal.SIGKILL)  # pull the plug (also on a child that never got there)
        _, status = os.waitpid(pid, 0)
    assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL
    temps = sorted(p for p in on_disk if ".tmp-" in p)
    if "temp" in step:
        assert temps, f"no temp file at {step!r}: {sorted(on_disk)}"
    rep = resume_like_the_daemon(f)
    assert sorted(rep.removed_temp) == temps  # exactly the temp files the kill left behind
    assert rep.torn_manifest_line == (step == "manifest line half written")
    if step in ("image renamed, not listed", "manifest line half written"):
        assert rep.relisted == ["images/front/view_002.png"]  # the whole image is kept, listed again
    assert_whole(f, before)
    assert f.events()[-1]["event"] == "resume"
    for line in (f.path / "events.jsonl").read_bytes().splitlines():  # a torn event line was cut
        json.loads(line)


# ---- the daemon itself re-captures a corrupt view -----------------------------------------
def test_daemon_resume_recaptures_a_corrupt_view(sim_daemon, tmp_path):
    """issue 13 defect 1: garbage over a captured image before a resume; the daemon skipped
    the view (captured without the hash), marked the scan complete and queued it, and the
    worker's verify failed. Now the view is captured again and verify passes."""
    from station.stages import run_stages

    data = tmp_path / "data"
    first = sim_daemon(data, views=3)
    first.start_up()
    # SIGTERM once view 1 is captured: the scan stays resumable at view 2
    first.on_progress = lambda done, views, phase: phase == "captured" and done == 2 and first.terminate()
    out = first.scan("P7")
    folder = out.folder
    assert out.status == "interrupted" and folder.status()["status"] == "scanning"
    assert folder.captured() == {(c, v) for c in ("front", "oblique") for v in (0, 1)}
    bad = folder.path / "images/front/view_001.png"
    garbage = b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4
    bad.write_bytes(garbage)
    kept = {p: p.read_bytes() for p in folder.path.glob("images/*/*.png") if p != bad}
    assert len(kept) == 3

    again = sim_daemon(data, views=3, resume_policy="resume")  # the restart
    again.start_up()
    outcome = again.last_outcome
    assert outcome is not None and outcome.status == "complete" and outcome.job_id is not None
    doc = folder.status()
    assert doc["status"] == "complete" and doc["resumes"] == 1 and folder.missing() == []
    assert (folder.path / "rejected/images/front/view_001.png").read_bytes() == garbage
    assert bad.read_bytes() != garbage
    assert all(p.read_bytes() == data for p, data in kept.items())  # the good views were not taken again
    (ev,) = [e for e in folder.events() if e["event"] == "resume"]
    assert [r["image"] for r in ev["rejected"]] == ["images/front/view_001.png"]
    assert [r["stage"] for r in run_stages(folder, only=["verify"])] == ["verify"]  # raises if it fails
