"""A child process's tie to its parent (Linux prctl): it dies with the parent, and it names itself."""

from __future__ import annotations

import ctypes
import signal

PR_SET_PDEATHSIG, PR_SET_NAME = 1, 15


def _prctl(option: int, value: int | bytes) -> None:
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(option, value)
    except OSError:
        pass  # not Linux's libc: the launcher still ends its children in order, only not on its own SIGKILL


def die_with_parent(signum: int = signal.SIGTERM) -> None:
    """This process gets `signum` when its parent dies, even by SIGKILL."""
    _prctl(PR_SET_PDEATHSIG, signum)


def set_process_name(name: str) -> None:
    """The name `ps -o comm` and psutil's name() show (15 bytes at most)."""
    _prctl(PR_SET_NAME, name.encode()[:15])
