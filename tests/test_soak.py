"""The soak runner in short: one swarm under every kind of fault, and the invariants it checks (scripts/soak.py)."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from .conftest import BIN, ROOT, load_script

pytestmark = pytest.mark.ros
SOAK = ROOT / "scripts" / "soak.py"
KINDS = {"agent_kill", "agent_stop", "sim_restart", "monitor_restart", "discovery_kill", "launcher_kill", "loss",
         "delay"}


def run_soak(policy: Path, out: Path, *extra: str, timeout: float) -> tuple[subprocess.CompletedProcess, dict]:
    done = subprocess.run([str(BIN / "python"), str(SOAK), "--policy", str(policy), "--out", str(out), *extra],
                          capture_output=True, text=True, timeout=timeout)
    report = json.loads((out / "soak.json").read_text()) if (out / "soak.json").exists() else {}
    return done, report


def test_rss_slopes_tell_a_leak_from_a_level_that_was_reached() -> None:
    slopes = load_script("soak").slopes
    hours = np.linspace(0.0, 1.0, 61)
    leak_whole, leak_late = slopes(hours, 300.0 + 6.0 * hours)
    assert leak_whole == pytest.approx(6.0) and leak_late == pytest.approx(6.0)
    level_whole, level_late = slopes(hours, 300.0 + 30.0 * np.minimum(hours, 0.1))  # 3 MiB in 6 minutes, then flat
    assert level_whole > 0.5 and level_late == pytest.approx(0.0, abs=1e-9)


def test_resident_memory_splits_into_anonymous_and_file_backed_pages() -> None:
    resident_mib = load_script("soak").resident_mib
    rss, anon, file = resident_mib(os.getpid())
    assert anon > 0 and file > 0 and anon + file <= rss + 1.0  # RSS also counts shared memory pages
    done = subprocess.Popen(["true"])
    done.wait()
    assert resident_mib(done.pid) is None


def test_the_memory_figure_is_drawn_again_from_a_runs_samples(tmp_path: Path) -> None:
    rows = [[60.0 * k, 340.0 + 0.1 * k, 280.0 + 0.1 * k, 33.0] for k in range(30)]
    (tmp_path / "rss_samples.json").write_text(json.dumps({"4242": {"process": "dcc_agent_0",
                                                                    "t_rss_anon_file_mib": rows}}))
    drawn = subprocess.run([str(BIN / "python"), str(SOAK), "--memory-figure", str(tmp_path), "--rss-warmup", "300"],
                           capture_output=True, text=True, timeout=120)
    assert drawn.returncode == 0, drawn.stderr
    assert (tmp_path / "soak_memory.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (tmp_path / "rss_samples.json").write_text("{not json")
    broken = subprocess.run([str(BIN / "python"), str(SOAK), "--memory-figure", str(tmp_path)],
                            capture_output=True, text=True, timeout=120)
    assert broken.returncode == 2 and len(broken.stderr.strip().splitlines()) == 1
    assert "rss_samples.json" in broken.stderr


def test_live_memory_growth_is_fitted_after_each_processs_warm_up(tmp_path: Path) -> None:
    heap_in_use_growth = load_script("soak").heap_in_use_growth
    mib = 2**20
    rows = [{"t": 30.0 * k, "in_use": int((150 + (20 if k < 20 else 6 * 30.0 * k / 3600)) * mib), "free": 0,
             "mmapped": 0, "py_blocks": 1000} for k in range(121)]  # a jump while warming up, then 6 MiB per hour
    text = "\n".join(json.dumps(r) for r in rows)
    (tmp_path / "dcc_agent_3_4242.jsonl").write_text(text + '\n{"t": 3630.0, "in_u')  # cut short by a SIGKILL
    (tmp_path / "dcc_agent_4_4343.jsonl").write_text("\n".join(json.dumps(r) for r in rows[:30]))  # lived 15 min
    growth = heap_in_use_growth(tmp_path, warmup_s=600.0, min_span_s=600.0)
    assert growth["processes"] == 1 and growth["series"][0]["process"] == "dcc_agent_3_4242"
    assert growth["max_mib_per_hour"] == growth["agents_median_mib_per_hour"] == 6.0
    assert growth["series"][0]["py_blocks_growth_per_hour"] == 0


def rejoined_while_server_down(report: dict) -> list[dict]:
    return [f for f in report["faults"] if f["kind"] == "agent_kill" and "discovery_server" in f.get("note", "")]


@pytest.mark.slow
def test_short_soak_keeps_every_invariant_under_every_kind_of_fault(lively_policy: Path, tmp_path: Path) -> None:
    out = tmp_path / "soak"
    # About 3.5 minutes at 8 agent processes, a fault 3-6 s after the last one recovered: each kind at least once.
    # RSS series this short say little about growth per hour: that invariant is left to long soaks (--rss-min-span).
    done, report = run_soak(lively_policy, out, "--agents", "8", "--minutes", "3.5", "--seed", "5", "--fault-every",
                            "3", "6", "--discovery-kills", "1", "--settle", "20", "--domain", "64", "--heap-stats",
                            timeout=900)
    assert done.returncode == 0, (done.stdout[-3000:], report.get("violations"))
    assert report["ok"] and not report["violations"]
    assert set(report["fault_kinds"]) == KINDS, report["fault_kinds"]
    assert report["steps"] == report["trace_lines"] > 100
    assert report["duplicate_trace_lines"] == report["lost_trace_lines"] == report["conflicts"] == 0
    assert report["monitor_steps_compared"] > 0.5 * report["steps"] and report["monitor_mismatches"] == 0
    assert report["unrecovered_faults"] == [] and report["leaked"] == []
    assert report["segments"] >= 3, "every simulator and monitor restart started a fresh segment"
    ready = [line for log in (out / "sim").glob("seg_*/logs/monitor.log") for line in log.read_text().splitlines()
             if "ready after" in line]
    assert len(ready) >= report["segments"] and all("acked by 8 of 8 agents" in line for line in ready), \
        "each monitor counted only once every agent's writers had matched its readers"
    killed = [f for f in report["faults"] if f["kind"] == "launcher_kill"]
    assert all(f["left_after_kill"] == [] and f["agent_back_s"] <= f["bound_s"] for f in killed), killed
    assert all(f["recovered_s"] <= f["bound_s"] for f in report["faults"])
    assert rejoined_while_server_down(report), "an agent was killed while a discovery server was down"
    assert (out / "faults.jsonl").read_text().count("\n") == len(report["faults"])
    assert (out / "soak.png").stat().st_size > 10_000
    heap_files = list((out / "heap_stats").glob("dcc_agent_*.jsonl"))
    first_lines = [json.loads(f.read_text().splitlines()[0]) for f in heap_files]
    assert len(heap_files) >= 8 and all(line["in_use"] > 0 for line in first_lines)
    assert report["malloc"] == "jemalloc" and all(line["malloc"] == "jemalloc" for line in first_lines), \
        "every agent allocates through the preloaded jemalloc by default"


def test_an_agent_killed_while_a_discovery_server_is_down_rejoins(lively_policy: Path, tmp_path: Path) -> None:
    """No single point of failure in discovery: every participant is a client of two servers; one is killed, then
    an agent, whose respawn must find the swarm through the other server; then the server comes back."""
    done, report = run_soak(lively_policy, tmp_path / "soak", "--agents", "4", "--minutes", "1.6", "--seed", "2",
                            "--kinds", "discovery_kill", "--discovery-kills", "1", "--fault-every", "5", "8",
                            "--settle", "5", "--domain", "65", timeout=600)
    assert done.returncode == 0, (done.stdout[-3000:], report.get("violations"))
    rejoined = rejoined_while_server_down(report)
    assert len(rejoined) == 1 and rejoined[0]["agent_back_s"] is not None, report["faults"]
    assert rejoined[0]["agent_back_s"] <= report["bounds_s"]["agent_back"]
    assert rejoined[0]["recovered_s"] <= rejoined[0]["bound_s"]
    server = next(f for f in report["faults"] if f["kind"] == "discovery_kill")
    assert server["recovered_s"] <= server["bound_s"], "the swarm went on stepping with one server gone"
    assert report["leaked"] == []
