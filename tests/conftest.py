"""Shared fixtures: the venv's interpreter, and an isolated ROS 2 environment per test.

Every ROS test gets its own DDS domain id so tests (and developers' runs) never hear each other.
"""

from __future__ import annotations

import os
import random
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
VENV_PYTHON = ROOT / ".venv" / "bin" / "python"


def _free_domain_id() -> int:
    # Fast DDS maps a domain id to UDP ports; 0..101 is the range every platform accepts.
    return random.SystemRandom().randrange(1, 101)


@pytest.fixture
def venv_python() -> str:
    return str(VENV_PYTHON if VENV_PYTHON.exists() else Path(sys.executable))


@pytest.fixture
def ros_env(tmp_path: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(_free_domain_id())
    env["ROS_LOG_DIR"] = str(tmp_path / "ros_log")
    env["RMW_IMPLEMENTATION"] = "rmw_fastrtps_cpp"
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONUNBUFFERED"] = "1"
    return env
