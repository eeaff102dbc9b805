"""The process's allocator: which one (jemalloc preloaded, or glibc's), its heap trim, and its own view of memory,
written every heap trim when `HEAP_STATS_ENV` names a folder.

The resident size a soak samples from /proc mixes live memory with freed pages the allocator keeps, and the heap's
swings hide a slow growth for tens of minutes. The allocator's own figures tell them apart (glibc's `mallinfo2`,
jemalloc's `stats.*`): `in_use` (bytes handed out and not freed, every arena) grows only with live memory, `free`
(kept by the allocator) swings. `py_blocks` (the blocks Python's own allocator has out) says whether live growth is
Python objects or native code (DDS, torch).

glibc keeps freed chunks between live ones, and a node that creates DDS endpoints for hours fragments its heap;
jemalloc's size-class slabs do not (docs/benchmarks.md#soak), so `dcc-swarm` preloads the jemalloc that Ray's wheel
ships into every process it starts (`malloc_env`) unless told `--malloc glibc`.
"""

from __future__ import annotations

import ctypes
import functools
import importlib.util
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

HEAP_STATS_ENV = "DCC_HEAP_STATS_DIR"


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                     "fsmblks", "uordblks", "fordblks", "keepcost")]


@dataclass(frozen=True)
class HeapFigures:
    in_use: int  # bytes handed out and not freed
    free: int  # bytes the allocator keeps resident without handing them out
    mapped: int  # bytes the allocator has mapped (glibc: its own mmaps of large blocks)


@functools.cache
def glibc() -> ctypes.CDLL | None:
    """The process's glibc, loaded once (None where the C library is another)."""
    try:
        return ctypes.CDLL("libc.so.6")
    except OSError:
        return None


@functools.cache
def jemalloc_library() -> Path | None:
    """The jemalloc shared library that Ray's wheel ships (`ray/core/libjemalloc.so`), found without importing Ray;
    None when Ray or the file is missing."""
    spec = importlib.util.find_spec("ray")
    if spec is None or spec.origin is None:
        return None
    path = Path(spec.origin).parent / "core" / "libjemalloc.so"
    return path if path.is_file() else None


PRELOAD_ENV = "LD_PRELOAD"
MALLOCS = ("jemalloc", "glibc")


def malloc_env(env: dict[str, str], malloc: str) -> dict[str, str]:
    """`env` for processes that allocate through `malloc`: "jemalloc" puts Ray's jemalloc first in LD_PRELOAD,
    "glibc" leaves `env` as it is. ValueError when jemalloc is asked for and Ray's wheel has none."""
    if malloc == "glibc":
        return env
    library = jemalloc_library()
    if library is None:
        raise ValueError("--malloc jemalloc: Ray's ray/core/libjemalloc.so was not found (install ray, or choose "
                         "glibc: --malloc glibc, or malloc:=glibc at launch)")
    preloaded = env.get(PRELOAD_ENV, "").split()
    if str(library) in preloaded:
        return env
    return {**env, PRELOAD_ENV: " ".join([str(library), *preloaded])}


@functools.cache
def jemalloc_ctl() -> Callable | None:
    """jemalloc's `mallctl` when jemalloc is this process's malloc (preloaded: `malloc_env`), else None."""
    mallctl = getattr(ctypes.CDLL(None), "mallctl", None)
    if mallctl is not None:
        mallctl.argtypes = [ctypes.c_char_p, ctypes.c_void_p, ctypes.POINTER(ctypes.c_size_t), ctypes.c_void_p,
                            ctypes.c_size_t]
        mallctl.restype = ctypes.c_int
    return mallctl


def _jemalloc_figures() -> HeapFigures:
    mallctl = jemalloc_ctl()
    epoch, size = ctypes.c_uint64(1), ctypes.c_size_t(8)
    mallctl(b"epoch", ctypes.byref(epoch), ctypes.byref(size), ctypes.byref(epoch), 8)  # refresh the counters

    def read(name: bytes) -> int:
        value, size = ctypes.c_size_t(), ctypes.c_size_t(ctypes.sizeof(ctypes.c_size_t))
        mallctl(name, ctypes.byref(value), ctypes.byref(size), None, 0)
        return value.value

    allocated = read(b"stats.allocated")
    return HeapFigures(in_use=allocated, free=read(b"stats.resident") - allocated, mapped=read(b"stats.mapped"))


def malloc_info() -> Callable[[], HeapFigures] | None:
    """The process's malloc figures (jemalloc's stats, or glibc's `mallinfo2`); None for any other malloc."""
    if jemalloc_ctl() is not None:
        return _jemalloc_figures
    mallinfo2 = getattr(glibc(), "mallinfo2", None)
    if mallinfo2 is None:
        return None
    mallinfo2.restype = _MallInfo2

    def figures() -> HeapFigures:
        m = mallinfo2()
        return HeapFigures(in_use=m.uordblks, free=m.fordblks, mapped=m.hblkhd)

    return figures


def heap_trim() -> Callable[[], None] | None:
    """Give freed pages back to the system: jemalloc purges every arena, glibc's `malloc_trim(0)`; None for
    another malloc."""
    mallctl = jemalloc_ctl()
    if mallctl is not None:
        return lambda: mallctl(b"arena.4096.purge", None, None, None, 0)  # 4096: MALLCTL_ARENAS_ALL
    trim = getattr(glibc(), "malloc_trim", None)
    if trim is None:
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return lambda: trim(0)


def heap_stats_writer() -> Callable[[], None] | None:
    """A function that appends one JSON line to DIR/<process name>_<pid>.jsonl; None when HEAP_STATS_ENV is unset
    or malloc is neither glibc's nor jemalloc. Each line: `t` (s since this call), `malloc` (which), `in_use` and
    `free` (bytes), `mmapped` (the allocator's own mappings, bytes), `py_blocks`."""
    folder = os.environ.get(HEAP_STATS_ENV, "")
    if not folder:
        return None
    figures = malloc_info()
    if figures is None:
        return None
    malloc = "jemalloc" if jemalloc_ctl() is not None else "glibc"
    with open("/proc/self/comm") as fh:  # agents forked from the zygote are named after their agent
        name = fh.read().strip()
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, f"{name}_{os.getpid()}.jsonl")
    t0 = time.monotonic()

    def write() -> None:
        m = figures()
        row = {"t": round(time.monotonic() - t0, 1), "malloc": malloc, "in_use": m.in_use, "free": m.free,
               "mmapped": m.mapped, "py_blocks": sys.getallocatedblocks()}
        with open(path, "a") as fh:
            fh.write(json.dumps(row) + "\n")

    return write
