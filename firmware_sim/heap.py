"""Keep the renderer's freed frame buffers in the process instead of handing them back.

A 1280 x 916 frame allocates and frees some 40 MB of short-lived numpy temporaries (rays,
hits, colours, samples). With glibc's default settings most of that goes back to the
kernel when freed (large blocks are mmap'd; the heap top is trimmed), and the next frame
faults the pages in again, zero-filled: 5,500-9,400 page faults and up to ~27 ms of
system time per frame in some processes, ~290 in others, as glibc's dynamic threshold
happens to settle (4 % of a frame's wall time on average, up to 13 %:
docs/simulated-camera.md, sixteenth sitting). Two glibc settings stop that: blocks up to
32 MB come from the heap, and the heap is trimmed only when over 1 GiB is free at its top.
The images do not change; the process keeps its high-water mark of memory resident (the
simulator's peak is what it needs anyway).

Process-wide, so only the simulator's modules call it; on a C library without `mallopt`
(musl, macOS) it does nothing.
"""

from __future__ import annotations

import ctypes
import os

M_TRIM_THRESHOLD = -1  # glibc's malloc.h
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 32 << 20  # glibc's largest allowed value on 64-bit
TRIM_THRESHOLD_BYTES = 1 << 30

_done = False


def keep_freed_memory() -> bool:
    """Set the two glibc malloc thresholds once per process; True if they were set (now or
    before). The environment's MALLOC_MMAP_THRESHOLD_ / MALLOC_TRIM_THRESHOLD_, when given,
    win: the user has chosen."""
    global _done
    if _done:
        return True
    if os.environ.get("MALLOC_MMAP_THRESHOLD_") or os.environ.get("MALLOC_TRIM_THRESHOLD_"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt  # the C library the interpreter runs on
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    _done = bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(
        mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
    return _done
