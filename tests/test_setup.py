"""`make setup` is idempotent, and a fresh clone bootstraps itself from nothing."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_second_setup_is_a_no_op() -> None:
    subprocess.run(["bash", "scripts/setup.sh"], cwd=ROOT, check=True, capture_output=True)
    stamps = ROOT / ".venv" / ".dcc-stamps"
    before = {p.name: p.stat().st_mtime_ns for p in stamps.iterdir()}
    assert {"requirements", "msgs", "packages"} <= set(before)
    done = subprocess.run(["bash", "scripts/setup.sh"], cwd=ROOT, check=True, capture_output=True, text=True)
    assert done.stdout == "" and done.stderr == "", "setup must be quiet when nothing fails"
    # Every stage writes its stamp only after it ran: an unchanged stamp is a stage that was skipped.
    assert {p.name: p.stat().st_mtime_ns for p in stamps.iterdir()} == before, "a no-op reran a stage"


def test_setup_names_a_missing_tool(tmp_path: Path) -> None:
    # A PATH without cmake: setup must stop at once with one actionable line, before touching a venv.
    bindir = tmp_path / "bin"
    bindir.mkdir()
    real_python = subprocess.run(["python3", "-c", "import os, sys; print(os.path.realpath(sys.executable))"],
                                 capture_output=True, text=True, check=True).stdout.strip()
    (bindir / "python3").symlink_to(real_python)
    for tool in ("bash", "cat", "sha256sum", "cut", "dirname", "cc", "c++", "make"):
        found = subprocess.run(["bash", "-c", f"command -v {tool}"], capture_output=True, text=True).stdout.strip()
        if found:
            (bindir / tool).symlink_to(found)
    done = subprocess.run([str(bindir / "bash"), "scripts/setup.sh"], cwd=ROOT, capture_output=True, text=True,
                          env={"PATH": str(bindir), "DCC_VENV": str(tmp_path / "venv"), "HOME": str(tmp_path)})
    assert done.returncode != 0
    expected = "setup: cmake not found: apt-get install cmake (needed to build dcc_msgs)"
    assert done.stderr.strip().splitlines() == [expected]
    assert not (tmp_path / "venv").exists()


@pytest.mark.slow
def test_fresh_clone_sets_itself_up(tmp_path: Path) -> None:
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
    done = subprocess.run(["make", "setup"], cwd=clone, capture_output=True, text=True, timeout=1500)
    assert done.returncode == 0, done.stdout + done.stderr
    py = clone / ".venv" / "bin" / "python"
    probe = subprocess.run(
        [str(py), "-c", "import rclpy, dcc_msgs.msg, dcc_core, dcc_ros, torch; "
         "print(dcc_msgs.msg.__file__); print(dcc_core.__file__)"],
        capture_output=True, text=True, check=True, cwd=tmp_path)  # not the clone, so no cwd import
    msgs_file, core_file = probe.stdout.split()
    assert msgs_file.startswith(str(clone / ".venv")), "dcc_msgs must come from the clone's own venv"
    assert core_file.startswith(str(clone)), "dcc_core must be the clone's own (editable) copy"
