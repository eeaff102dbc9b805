"""malloc's own figures per process (dcc_ros.heap_stats): live native memory is seen, freed memory is not."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from dcc_ros.heap_stats import jemalloc_library, malloc_env

from .conftest import BIN, ROOT

PROGRAM = """
import gc
from dcc_ros.heap_stats import heap_stats_writer, jemalloc_ctl
print("jemalloc" if jemalloc_ctl() else "glibc")
write = heap_stats_writer()
write()
kept = [bytearray(2048) for _ in range(10_000)]  # 20 MiB in blocks malloc serves from its heap
write()
del kept
gc.collect()
write()
"""


@pytest.mark.parametrize("malloc", ["glibc", "jemalloc"])
def test_heap_stats_follow_live_memory_and_name_the_process(tmp_path: Path, malloc: str) -> None:
    folder = tmp_path / "heap"
    env = {"DCC_HEAP_STATS_DIR": str(folder)}
    if malloc == "jemalloc":
        env["LD_PRELOAD"] = str(jemalloc_library())
    done = subprocess.run([str(BIN / "python"), "-c", PROGRAM], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == malloc  # the figures come from the malloc the process runs on
    (path,) = folder.glob("*.jsonl")
    assert path.stem.rsplit("_", 1)[1].isdigit()  # <process name>_<pid>
    before, during, after = (json.loads(line) for line in path.read_text().splitlines())
    mib = 2**20
    assert during["in_use"] - before["in_use"] > 19 * mib
    assert after["in_use"] - before["in_use"] < 2 * mib
    assert during["t"] >= before["t"] and isinstance(during["py_blocks"], int)


def test_no_folder_no_writer() -> None:
    done = subprocess.run([str(BIN / "python"), "-c", "from dcc_ros.heap_stats import heap_stats_writer as w; "
                           "assert w() is None"], env={}, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr


@pytest.mark.ros
def test_a_deeper_writer_history_costs_more_per_channel(ros_env: dict[str, str]) -> None:
    """scripts/channel_memory.py over real DDS: a history of 16 samples fills with more than one of 2."""
    done = subprocess.run([str(BIN / "python"), str(ROOT / "scripts" / "channel_memory.py"), "--writers", "20",
                           "--messages", "20", "--depths", "16", "2", "--runs", "1", "--domain",
                           ros_env["ROS_DOMAIN_ID"]], env=ros_env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    rows = {int(line.split()[0]): [float(x) for x in line.split()[1:]] for line in done.stdout.splitlines()[1:]}
    assert set(rows) == {16, 2}
    fill_16, fill_2 = rows[16][1], rows[2][1]
    assert fill_16 > 3 * fill_2 and fill_16 > 10.0, rows  # about 16 and 2 samples of 1.1 KB
    assert all(r[0] > 10.0 and r[3] > 1.0 for r in rows.values()), rows  # creating and matching cost something


def test_malloc_env_preloads_jemalloc_once_and_keeps_other_preloads() -> None:
    library = str(jemalloc_library())
    assert malloc_env({"A": "1"}, "glibc") == {"A": "1"}
    env = malloc_env({"LD_PRELOAD": "/opt/other.so"}, "jemalloc")
    assert env["LD_PRELOAD"] == f"{library} /opt/other.so"
    assert malloc_env(env, "jemalloc") == env, "preloaded once"


def test_dcc_swarm_refuses_jemalloc_without_the_library(tmp_path: Path) -> None:
    """Without Ray's jemalloc, --malloc jemalloc (the default) stops with one line naming the flag."""
    program = ("import sys, dcc_ros.heap_stats as h; h.jemalloc_library = lambda: None; "
               "from dcc_ros.swarm.cli import main; sys.exit(main(sys.argv[1:]))")
    done = subprocess.run([str(BIN / "python"), "-c", program, "--policy", str(ROOT / "models" / "dcc_policy.pt"),
                           "--agents", "2", "--map-size", "8", "--malloc", "jemalloc", "--out", str(tmp_path / "run")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines()[-1].startswith("dcc-swarm: --malloc jemalloc:"), done.stderr
