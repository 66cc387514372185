"""The simulator keeps freed frame buffers in its heap (firmware_sim/heap.py): a frame's
temporaries, freed together and allocated again by the next frame, cost no new page
faults."""

import resource

import numpy as np

from firmware_sim import heap


def _faults_per_frame(block_bytes: int, blocks: int, frames: int) -> float:
    """Minor page faults per 'frame' that allocates and touches `blocks` blocks and frees them
    all at its end, after a first frame that brings the pages in."""
    def frame():
        held = [np.ones(block_bytes, np.uint8) for _ in range(blocks)]
        del held

    frame()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(frames):
        frame()
    return (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / frames


def test_a_frame_s_freed_buffers_are_reused_without_page_faults(monkeypatch):
    monkeypatch.delenv("MALLOC_MMAP_THRESHOLD_", raising=False)
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    assert heap.keep_freed_memory()
    # three 12 MB blocks: glibc's defaults hand them back when freed together and fault
    # them in again (~1,100 faults a frame measured, of the 9,216 pages), the kept heap none
    faults = _faults_per_frame(12 * 2**20, 3, 5)
    assert faults < 100, f"{faults:.0f} page faults a frame re-allocating three freed 12 MB blocks"


def test_the_user_s_malloc_environment_wins(monkeypatch):
    monkeypatch.setattr(heap, "_done", False)
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "131072")
    assert heap.keep_freed_memory() is False
