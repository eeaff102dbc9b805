"""Shared fixtures: the venv's interpreter, and an isolated ROS 2 environment per test.

Every ROS test gets its own DDS domain id so tests (and developers' runs) never hear each other, and UDP on
loopback as dcc-swarm's processes use it (no shared memory, which a killed participant can leave blocked).
Whatever processes a test leaves behind, even ones its killed launcher orphaned, are stopped after it, so a
test that fails by timing out cannot slow down or block the tests after it.
"""

from __future__ import annotations

import ctypes
import functools
import importlib.util
import os
import random
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import numpy as np
import psutil
import pytest

ROOT = Path(__file__).resolve().parents[1]
BIN = ROOT / ".venv" / "bin"
VENV_PYTHON = BIN / "python"
MAX_STEPS = 24  # swarm tests compare the first steps; an untrained policy would run all 256
PR_SET_CHILD_SUBREAPER = 36


@functools.cache
def load_script(name: str) -> ModuleType:
    """scripts/NAME.py as a module (the scripts are not a package)."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up while decorating
    spec.loader.exec_module(module)
    return module


def pytest_configure(config: pytest.Config) -> None:
    # Orphans of a test's processes (children of a launcher killed at a timeout) are re-parented to pytest
    # instead of init, so the reaper below finds them.
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0)


@pytest.fixture(autouse=True)
def _reap_leftover_processes() -> Iterator[None]:
    me = psutil.Process()
    before = {child.pid for child in me.children(recursive=True)}
    yield
    left = [child for child in me.children(recursive=True) if child.pid not in before]
    for child in left:
        try:
            child.terminate()
        except psutil.NoSuchProcess:
            pass
    _, alive = psutil.wait_procs(left, timeout=5)
    for child in alive:
        try:
            child.kill()
        except psutil.NoSuchProcess:
            pass
    psutil.wait_procs(alive, timeout=5)


def _free_domain_id() -> int:
    # Fast DDS maps a domain id to UDP ports; 0..101 is the range every platform accepts.
    return random.SystemRandom().randrange(1, 101)


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread() -> Iterator[None]:
    # One intra-op thread: per-agent work is tiny, and on a shared 2-core machine a second OpenMP
    # thread mostly waits at barriers. Restored after each module for tests that choose their own.
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def venv_python() -> str:
    return str(VENV_PYTHON if VENV_PYTHON.exists() else Path(sys.executable))


@pytest.fixture
def ros_env(tmp_path: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(_free_domain_id())
    env["ROS_LOG_DIR"] = str(tmp_path / "ros_log")
    env["RMW_IMPLEMENTATION"] = "rmw_fastrtps_cpp"
    from dcc_ros.transport import LOOPBACK_PROFILE, PROFILES_ENV, RANGE_ENV

    env[PROFILES_ENV] = str(LOOPBACK_PROFILE)  # whatever the host's environment names
    # SUBNET: under LOCALHOST rmw_fastrtps replaces the profile's transports with its own; loopback confines.
    env[RANGE_ENV] = "SUBNET"
    env["PYTHONUNBUFFERED"] = "1"
    return env


@pytest.fixture(scope="session")
def lively_policy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Weights under which agents move and request each other (default-scale weights would not)."""
    import torch

    from dcc_core.policy import export_policy
    from dcc_core.policy.model import DCCNet, make_lively

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("policy") / "lively.pt"
    export_policy(make_lively(DCCNet(), seed=3), path, comm_mode="dcc")
    return path


def make_test_set(folder: Path, map_size: int, agents: int, seed: int, density: float = 0.2) -> Path:
    """A one-case test set (published format) of a seeded random instance."""
    from dcc_core.data.instances import random_instance
    from dcc_core.data.testsets import save

    path = folder / f"{map_size}length_{agents}agents_{density}density_seed{seed}.pth"
    save(path, [random_instance(np.random.default_rng(seed), map_size, agents, density)])
    return path


def swarm_command(policy: Path, test_set: Path, out: Path, *extra: str) -> list[str]:
    return [str(BIN / "dcc-swarm"), "--policy", str(policy), "--test-set", str(test_set), "--case", "0",
            "--max-steps", str(MAX_STEPS), "--out", str(out), "--quiet", *extra]


def run_swarm(policy: Path, test_set: Path, out: Path, env: dict[str, str], *extra: str,
              timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(swarm_command(policy, test_set, out, *extra), env=env, capture_output=True, text=True,
                          timeout=timeout)


def run_eval_trace(policy: Path, test_set: Path, trace: Path, comm_mode: str | None = None,
                   max_steps: int = MAX_STEPS, *extra: str) -> None:
    """The in-process per-agent rollout of the same policy and instance: the swarm's exact baseline."""
    cmd = [str(BIN / "dcc-eval"), "--policy", str(policy), "--test-set", str(test_set), "--form", "per-agent",
           "--max-steps", str(max_steps), "--workers", "1", "--no-progress", "--trace", str(trace), *extra]
    if comm_mode:
        cmd += ["--comm-mode", comm_mode]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
