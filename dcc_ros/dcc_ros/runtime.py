"""Node entry points: the executor, the spin loop (with optional profiling) and the shared `main`."""

from __future__ import annotations

import cProfile
import os
import signal
import sys
import time
from collections.abc import Callable

import rclpy
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from .heap_stats import heap_stats_writer, heap_trim

EXECUTORS = ("events", "single")


def make_executor(kind: str) -> Executor:
    """The executor every dcc_ros process spins.

    "events" (default): rclpy's C++ EventsExecutor, which dispatches each message or timer event straight
    to its callback; measured here it costs the agents about 40 % less CPU per step than "single", rclpy's
    SingleThreadedExecutor, which rebuilds its wait set in Python on every wake-up.
    """
    if checked_executor_kind(kind) == "events":
        from rclpy.experimental.events_executor import EventsExecutor

        return EventsExecutor()
    return SingleThreadedExecutor()


def checked_executor_kind(kind: str) -> str:
    if kind not in EXECUTORS:
        raise ValueError(f"executor must be one of {', '.join(EXECUTORS)}, got {kind!r}")
    return kind


# Set to a folder, every dcc_ros process writes a cProfile of its spin there (`python -m pstats FILE`).
PROFILE_ENV = "DCC_PROFILE_DIR"


# glibc keeps the pages a process freed between live blocks of its heap resident: a node that runs for hours
# (messages of every size allocated and freed from several threads) grows by that fragmentation, though its
# live memory does not. Every TRIM_EVERY_S the spin loop gives those pages back (`heap_stats.heap_trim`: glibc's
# malloc_trim, or a purge of jemalloc's arenas; another allocator: no-op).
TRIM_EVERY_S = 30.0


def heap_trimmer() -> Callable[[], None]:
    """malloc_trim(0), followed by a line of malloc statistics when `heap_stats.HEAP_STATS_ENV` is set."""
    trim = heap_trim()
    if trim is None:
        return lambda: None
    write_stats = heap_stats_writer()
    if write_stats is None:
        return trim

    def trim_and_write() -> None:
        trim()
        write_stats()

    return trim_and_write


# Set by SIGINT / SIGTERM: the spin loop ends at its next turn.
_stop_requested = False


def init_ros(argv: list[str] | None) -> None:
    """`rclpy.init` for a dcc_ros process: Ctrl-C and SIGTERM end the spin between two callbacks, never inside one.

    rclpy's own handlers shut the context down at once (a callback running then fails on its next publish) and call
    Python's, which raises KeyboardInterrupt at whatever line the callback is on: a simulator step could be half
    applied, its trace line written and its record not. Here a signal only sets a flag that `spin_while` reads.
    """
    global _stop_requested
    _stop_requested = False

    def request_stop(_signum: int, _frame: object) -> None:
        global _stop_requested
        _stop_requested = True

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, request_stop)
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)


def spin_while(executor: Executor, keep_going: Callable[[], bool] = lambda: True, period_s: float = 0.1) -> None:
    """Spin until shutdown (Ctrl-C, SIGTERM) or until `keep_going()` is false; trim the heap every TRIM_EVERY_S.

    A loop of bounded `spin_once` calls rather than `spin()`: the EventsExecutor's `spin()` of rclpy 7.1 does not
    return after a shutdown from a signal handler (it busy-loops), `spin_once` does.
    """
    profile_dir = os.environ.get(PROFILE_ENV, "")
    profiler = cProfile.Profile(time.thread_time) if profile_dir else None  # CPU time of this thread
    if profiler is not None:
        profiler.enable()
    trim, next_trim = heap_trimmer(), time.monotonic() + TRIM_EVERY_S
    try:
        while rclpy.ok() and not _stop_requested and keep_going():
            executor.spin_once(timeout_sec=period_s)
            if time.monotonic() >= next_trim:
                trim()
                next_trim = time.monotonic() + TRIM_EVERY_S
    finally:
        if profiler is not None:
            profiler.disable()
            os.makedirs(profile_dir, exist_ok=True)
            stem = os.path.join(profile_dir, f"{os.path.basename(sys.argv[0])}_{os.getpid()}")
            part = 0
            while os.path.exists(f"{stem}_{part}.prof"):  # a process may spin more than once
                part += 1
            profiler.dump_stats(f"{stem}_{part}.prof")


def run_nodes(prog: str, make_nodes: Callable[[], tuple[list[Node], str]], argv: list[str] | None = None,
              spin: Callable[[Executor, list[Node]], None] = lambda ex, _nodes: spin_while(ex),
              close: Callable[[list[Node]], None] | None = None) -> int:
    """The shared `main` of the dcc_ros processes: `make_nodes` returns the process's nodes and the executor kind
    (see `make_executor`). Nodes that refuse their parameters exit 2 with one line on stderr; Ctrl-C / SIGTERM end
    the spin (`init_ros`); `close` always runs (files flushed, records written). The largest `exit_code`
    attribute of the nodes, if any has one, is the process's exit status."""
    init_ros(argv)
    try:
        nodes, executor_kind = make_nodes()
        executor = make_executor(executor_kind)
    except (ValueError, OSError, RuntimeError) as err:
        print(f"{prog}: {err}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    for node in nodes:
        executor.add_node(node)
    try:
        spin(executor, nodes)
    except ExternalShutdownException:  # a shutdown from elsewhere in the process; signals only stop the loop
        pass
    finally:
        if close is not None:
            close(nodes)
        executor.shutdown()
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()
    return max(int(getattr(node, "exit_code", 0)) for node in nodes)


def run_node(prog: str, make_node: Callable[[], Node], argv: list[str] | None = None,
             spin: Callable[[Executor, Node], None] = lambda ex, _node: spin_while(ex),
             close: Callable[[Node], None] | None = None) -> int:
    """`run_nodes` for a process of one node, which takes the `executor` parameter."""

    def make_nodes() -> tuple[list[Node], str]:
        node = make_node()
        return [node], str(node.declare_parameter("executor", "events").value)

    return run_nodes(prog, make_nodes, argv, spin=lambda ex, nodes: spin(ex, nodes[0]),
                     close=None if close is None else lambda nodes: close(nodes[0]))
