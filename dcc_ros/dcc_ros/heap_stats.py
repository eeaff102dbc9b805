"""Malloc's own view of a process's memory, written every heap trim when `HEAP_STATS_ENV` names a folder.

The resident size a soak samples from /proc mixes live memory with freed pages the allocator keeps, and the heap's
swings hide a slow growth for tens of minutes. glibc's `mallinfo2` tells them apart: `in_use` (bytes handed out and
not freed, every arena) grows only with live memory, `free` (kept by the allocator) swings. `py_blocks` (the blocks
Python's own allocator has out) says whether live growth is Python objects or native code (DDS, torch).
"""

from __future__ import annotations

import ctypes
import functools
import json
import os
import sys
import time
from collections.abc import Callable

HEAP_STATS_ENV = "DCC_HEAP_STATS_DIR"


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                     "fsmblks", "uordblks", "fordblks", "keepcost")]


@functools.cache
def glibc() -> ctypes.CDLL | None:
    """The process's glibc, loaded once (None where the C library is another)."""
    try:
        return ctypes.CDLL("libc.so.6")
    except OSError:
        return None


def malloc_info() -> Callable[[], _MallInfo2] | None:
    """glibc's `mallinfo2` (None where malloc is not glibc's): `uordblks` in use, `fordblks` free, `hblkhd` mmapped."""
    mallinfo2 = getattr(glibc(), "mallinfo2", None)
    if mallinfo2 is None:
        return None
    mallinfo2.restype = _MallInfo2
    return mallinfo2


def heap_stats_writer() -> Callable[[], None] | None:
    """A function that appends one JSON line to DIR/<process name>_<pid>.jsonl; None when HEAP_STATS_ENV is unset
    or malloc is not glibc's. Each line: `t` (s since this call), `in_use` and `free` (malloc, bytes), `mmapped`
    (malloc's own mmaps, bytes), `py_blocks`."""
    folder = os.environ.get(HEAP_STATS_ENV, "")
    if not folder:
        return None
    mallinfo2 = malloc_info()
    if mallinfo2 is None:
        return None
    with open("/proc/self/comm") as fh:  # agents forked from the zygote are named after their agent
        name = fh.read().strip()
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, f"{name}_{os.getpid()}.jsonl")
    t0 = time.monotonic()

    def write() -> None:
        m = mallinfo2()
        row = {"t": round(time.monotonic() - t0, 1), "in_use": m.uordblks, "free": m.fordblks, "mmapped": m.hblkhd,
               "py_blocks": sys.getallocatedblocks()}
        with open(path, "a") as fh:
            fh.write(json.dumps(row) + "\n")

    return write
