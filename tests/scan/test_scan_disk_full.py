"""The disk filling up mid-scan: a real full file system (a 1 MiB tmpfs).

Mounting needs root (the test machines run as root). Where mounting is refused, the
same test runs with the low-level writes failing with ENOSPC once a byte budget is
spent, which exercises the same error paths but not the kernel's.
"""

from __future__ import annotations

import builtins
import errno
import os
import subprocess

import numpy as np
import pytest

from station.scan.folder import ScanWriteError
from station.scan.manifest import sha256_file
from station.scan.resume import recover


@pytest.fixture
def small_disk(tmp_path, monkeypatch):
    mnt = tmp_path / "small"
    mnt.mkdir()
    try:
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)],
                           capture_output=True, text=True)
        mounted = r.returncode == 0
    except OSError:  # no mount binary
        mounted = False
    if mounted:
        yield mnt, "tmpfs"
        subprocess.run(["umount", str(mnt)], check=True)
        return
    # fallback: a byte budget on the writes that station.atomic and the manifest make
    budget = {"left": 1 << 20}
    real_write, real_open = os.write, builtins.open

    def spend(n):
        if budget["left"] < n:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        budget["left"] -= n

    def write(fd, data):
        spend(len(data))
        return real_write(fd, data)

    class File:
        def __init__(self, f):
            self._f = f

        def write(self, data):
            spend(len(data))
            return self._f.write(data)

        def __getattr__(self, k):
            return getattr(self._f, k)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self._f.close()

    def opener(*a, **k):
        return File(real_open(*a, **k))

    import station.atomic
    import station.scan.manifest

    monkeypatch.setattr(station.scan.manifest.os, "write", write)
    monkeypatch.setattr(station.atomic, "open", opener, raising=False)
    yield mnt, "simulated ENOSPC"


def test_disk_full_stops_with_a_clear_error_and_keeps_what_was_written(small_disk, make_scan):
    mnt, how = small_disk
    f = make_scan(views=72, cameras=("front",), data_dir=mnt)
    rng = np.random.default_rng(7)
    written = []
    with pytest.raises(ScanWriteError) as ei:
        for v in range(72):
            # incompressible 100x100 views (~30 kB each): the 1 MiB disk holds ~25 of them
            f.write_view("front", v, v * 5.0, rng.integers(0, 256, (100, 100, 3), dtype=np.uint8), {})
            written.append(v)
    err = ei.value
    assert err.errno == errno.ENOSPC, how
    msg = str(err)
    assert "disk full" in msg and f.path.name in msg and "intact" in msg, msg
    assert f"view_{len(written):03d}.png" in msg or "manifest.jsonl" in msg, msg
    assert 5 <= len(written) < 72
    # every image written before is intact, listed and hash-matches; no temp files remain
    assert f.captured() == {("front", v) for v in written}
    assert {r["view"] for r in f.manifest()} == set(written)
    assert all(sha256_file(f.path / r["image"]) == r["sha256"] for r in f.manifest())
    assert not [p for p in f.path.rglob(".*") if ".tmp-" in p.name]
    # the reserve was released, so the final status can still be written on the full disk
    f.set_status("failed", message=msg, reason="disk full")
    assert f.status()["status"] == "failed" and f.status()["captured"] == len(written)
    assert recover(f).first_missing_view == len(written)
