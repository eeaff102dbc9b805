"""Tests of dcc-eval: the built-in policies, the episode loop, outputs (JSON, table, plot, trace), bad input."""

from __future__ import annotations

import json
import pickle
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from dcc_core import evaluate
from dcc_core.data import testsets
from dcc_core.data.instances import random_instance
from dcc_core.data.trace import read_trace
from dcc_core.world.grid import distance_maps
from dcc_core.world.mapf import MAPFWorld

CONTRACT_KEYS = {"test_set", "policy", "comm_mode", "cases", "success_rate", "avg_steps", "avg_requests"}


def make_set(directory: Path, size: int, agents: int, count: int, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    cases = [random_instance(rng, size, agents, 0.2) for _ in range(count)]
    return testsets.save(directory / testsets.testset_filename(size, agents, 0.2), cases)


@pytest.fixture(scope="module")
def tiny_sets(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    directory = tmp_path_factory.mktemp("sets")
    return [make_set(directory, 10, 2, 4, seed=1), make_set(directory, 12, 4, 3, seed=2)]


def dcc_eval(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dcc_core.evaluate", "--no-progress", *args],
                          capture_output=True, text=True, timeout=120)


def replay_trace(lines: list[dict], case: testsets.Case) -> None:
    """The trace must be exactly what the world does with the traced actions."""
    world = MAPFWorld(*case)
    for t, line in enumerate(lines):
        assert line["step"] == t
        assert line["positions"] == world.positions.tolist()
        result = world.step(line["actions"])
        np.testing.assert_allclose(line["rewards"], result.rewards, atol=1e-6)
        assert line["requests"] == []


# ---------------------------------------------------------------- policies and episode loop


def test_shortest_path_actions_break_ties_in_action_order() -> None:
    grid = np.zeros((5, 5), dtype=np.int64)
    goals = np.array([[0, 0], [4, 4], [2, 2]])
    positions = np.array([[2, 2], [2, 2], [2, 2]])  # goal up-left, down-right, here
    actions = evaluate.shortest_path_actions(distance_maps(grid, goals), positions)
    assert actions.tolist() == [0, 1, 4]  # up before left, down before right, stay on goal
    grid[1, 2] = 1  # up is blocked: the path to (0, 0) now starts left
    actions = evaluate.shortest_path_actions(distance_maps(grid, goals[:1]), positions[:1])
    assert actions.tolist() == [2]


def test_follow_walks_a_single_agent_along_a_shortest_path() -> None:
    rng = np.random.default_rng(4)
    for _ in range(5):
        grid, starts, goals = random_instance(rng, 15, 1, 0.3)
        result = evaluate.run_case(evaluate.FollowPolicy(), 0, grid, starts, goals)
        assert result.success
        assert result.steps == distance_maps(grid, goals)[0][tuple(starts[0])]


def test_expert_solves_and_respects_the_distance_lower_bound() -> None:
    rng = np.random.default_rng(5)
    for case in range(4):
        grid, starts, goals = random_instance(rng, 12, 6, 0.2)
        result = evaluate.run_case(evaluate.ExpertPolicy(10.0), case, grid, starts, goals, record_trace=True)
        assert result.success and result.requests == 0
        lower_bound = distance_maps(grid, goals)[np.arange(6), starts[:, 0], starts[:, 1]].max()
        assert result.steps >= lower_bound
        assert len(result.trace) == result.steps


class _NoPlan:
    def reset(self, world: MAPFWorld) -> None:
        raise evaluate.NoPlanError("nothing")

    def act(self, world: MAPFWorld):  # pragma: no cover - never reached
        raise AssertionError


class _Stay:
    """Never moves, requests one pair per step: checks the step limit and the request count."""

    def reset(self, world: MAPFWorld) -> None:
        pass

    def act(self, world: MAPFWorld):
        return np.full(world.num_agents, 4), np.array([[1, 0]])


def test_failures_count_the_step_limit() -> None:
    grid, starts, goals = random_instance(np.random.default_rng(0), 10, 2, 0.0)
    no_plan = evaluate.run_case(_NoPlan(), 3, grid, starts, goals)
    assert (no_plan.case, no_plan.success, no_plan.steps, no_plan.requests) == (3, False, 256, 0)
    stay = evaluate.run_case(_Stay(), 0, grid, starts, goals, record_trace=True)
    assert (stay.success, stay.steps, stay.requests, len(stay.trace)) == (False, 256, 256, 256)
    big = random_instance(np.random.default_rng(0), 41, 1, 0.0)
    assert evaluate.run_case(_NoPlan(), 0, *big).steps == 386


# ---------------------------------------------------------------- dcc-eval end to end


@pytest.mark.parametrize("policy", ["follow", "expert"])
def test_dcc_eval_end_to_end(tmp_path: Path, tiny_sets: list[Path], policy: str) -> None:
    out = tmp_path / "result.json"
    trace = tmp_path / "trace.jsonl"
    done = dcc_eval("--policy", policy, "--test-set", *map(str, tiny_sets), "--json", str(out),
                    "--trace", str(trace), "--workers", "2")
    assert done.returncode == 0, done.stderr
    records = json.loads(out.read_text())
    assert isinstance(records, list) and len(records) == 2
    sets = [evaluate.TestSet(path, testsets.load(path)) for path in tiny_sets]
    for record, test_set, trace_path in zip(records, sets, evaluate.trace_paths(trace, sets), strict=True):
        assert CONTRACT_KEYS <= set(record)
        assert record["test_set"] == str(test_set.path) and record["policy"] == policy
        assert record["comm_mode"] == "none" and record["avg_requests"] == 0
        assert record["cases"] == len(test_set.cases) == len(record["per_case"])
        per_case = record["per_case"]
        assert record["success_rate"] == pytest.approx(np.mean([c["success"] for c in per_case]))
        assert record["avg_steps"] == pytest.approx(np.mean([c["steps"] for c in per_case]))
        assert all(c["steps"] == 256 for c in per_case if not c["success"])
        if policy == "expert":
            assert record["success_rate"] == 1.0
        # One trace file per set; its lines replay exactly in the world, case by case.
        assert trace_path.name == f"trace.{test_set.label}.jsonl"
        lines = read_trace(trace_path)
        assert len(lines) == sum(c["steps"] for c in per_case)
        for k, case in enumerate(test_set.cases):
            replay_trace([line for line in lines if line["case"] == k], case)
        assert f"| {test_set.path.name} |" in done.stdout
    assert (tmp_path / "result.md").read_text().count("\n") == 4
    assert (tmp_path / "result.png").read_bytes()[:4] == b"\x89PNG"


def test_single_set_writes_one_object_and_one_trace(tmp_path: Path, tiny_sets: list[Path]) -> None:
    out, trace = tmp_path / "one.json", tmp_path / "one.jsonl"
    code = evaluate.main(["--policy", "follow", "--test-set", str(tiny_sets[0]), "--cases", "2",
                          "--json", str(out), "--trace", str(trace), "--workers", "1", "--no-progress"])
    assert code == 0
    record = json.loads(out.read_text())
    assert isinstance(record, dict) and record["cases"] == 2
    assert {line["case"] for line in read_trace(trace)} == {0, 1}
    # Re-running replaces the trace rather than appending to it.
    evaluate.main(["--policy", "follow", "--test-set", str(tiny_sets[0]), "--cases", "1",
                   "--trace", str(trace), "--workers", "1", "--no-progress"])
    assert {line["case"] for line in read_trace(trace)} == {0}


# ---------------------------------------------------------------- bad input


def run_main(capsys: pytest.CaptureFixture, args: list[str]) -> tuple[int, str]:
    try:
        code = evaluate.main([*args, "--no-progress", "--workers", "1"])
    except SystemExit as exit_:  # argparse
        code = exit_.code
    return code, capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--policy", "follow", "--test-set", "missing.pth"], "missing.pth: No such file"),
        (["--policy", "cleverest", "--test-set", "{set}"], "unknown policy 'cleverest'"),
        (["--policy", "follow", "--test-set", "{set}", "--cases", "0"], "expected a positive integer, got 0"),
        (["--policy", "follow", "--test-set", "{set}", "--cases", "two"], "expected a positive integer"),
        (["--policy", "follow", "--test-set", "{set}", "--cases", "99"], "--cases 99 exceeds the 4 cases"),
        (["--policy", "follow", "--test-set", "{set}", "--comm-mode", "dcc"], "apply to learned policies"),
        (["--policy", "{bad}", "--test-set", "{set}"], "is not a PyTorch state_dict file"),
        (["--policy", "follow", "--test-set", "{bad}"], "case 0: start of agent 0"),
    ],
)
@pytest.mark.filterwarnings("error")  # one line means no warning printed beside it either
def test_bad_input_is_one_line_error(tmp_path: Path, tiny_sets: list[Path], capsys: pytest.CaptureFixture,
                                     args: list[str], message: str) -> None:
    grid = np.zeros((5, 5), dtype=np.int64)
    grid[0, 0] = 1
    bad = tmp_path / "bad.pth"
    bad.write_bytes(pickle.dumps([(grid, np.array([[0, 0]]), np.array([[1, 1]]))]))
    args = [a.format(set=tiny_sets[0], bad=bad) for a in args]
    code, err = run_main(capsys, args)
    assert code != 0
    assert err.count("\n") == 1 and err.startswith("dcc-eval: error: "), err
    assert message in err


def test_bad_input_from_the_console_script_has_no_traceback(tiny_sets: list[Path]) -> None:
    done = dcc_eval("--policy", "nobody", "--test-set", str(tiny_sets[0]))
    assert done.returncode != 0
    assert done.stderr.strip().count("\n") == 0 and "Traceback" not in done.stderr
    assert "unknown policy 'nobody'" in done.stderr


# ---------------------------------------------------------------- learned policies (TorchScript)


@pytest.fixture(scope="module")
def lively_policy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A randomly initialised exported policy whose agents move and request each other."""
    from dcc_core.policy import export_policy
    from dcc_core.policy.model import DCCNet, make_lively

    return export_policy(make_lively(DCCNet(), seed=3), tmp_path_factory.mktemp("policy") / "lively.pt")


@pytest.fixture(scope="module")
def crowded_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # Many agents on a small map, so that every agent has neighbours in view.
    return make_set(tmp_path_factory.mktemp("crowded"), 10, 12, 2, seed=7)


LEARNED_MAX_STEPS = 24  # untrained agents never finish: a short limit keeps these tests quick


def run_learned(policy: Path, test_set: Path, out: Path, *extra: str) -> tuple[dict, list[dict]]:
    code = evaluate.main(["--policy", str(policy), "--test-set", str(test_set), "--json", str(out.with_suffix(".json")),
                          "--trace", str(out.with_suffix(".jsonl")), "--workers", "1", "--no-progress",
                          "--max-steps", str(LEARNED_MAX_STEPS), *extra])
    assert code == 0
    return json.loads(out.with_suffix(".json").read_text()), read_trace(out.with_suffix(".jsonl"))


def neighbours_in_view(positions: list[list[int]]) -> list[list[int]]:
    p = np.array(positions)
    return [[j for j in range(len(p)) if j != i and np.abs(p[j] - p[i]).max() <= 4] for i in range(len(p))]


def test_learned_policy_comm_modes(tmp_path: Path, lively_policy: Path, crowded_set: Path) -> None:
    cases = testsets.load(crowded_set)
    for mode in ("dcc", "rr-n2", "none"):
        record, lines = run_learned(lively_policy, crowded_set, tmp_path / mode, "--comm-mode", mode)
        assert CONTRACT_KEYS <= set(record) and record["comm_mode"] == mode and record["form"] == "batched"
        assert record["max_steps"] == LEARNED_MAX_STEPS
        assert all(c["steps"] == LEARNED_MAX_STEPS for c in record["per_case"] if not c["success"])
        assert record["avg_requests"] == pytest.approx(np.mean([len(line["requests"]) for line in lines]) *
                                                       len(lines) / len(cases))
        for line in lines:
            in_view = neighbours_in_view(line["positions"])
            assert line["requests"] == sorted(line["requests"])
            assert all(j in in_view[i] for i, j in line["requests"])  # only FOV neighbours are asked
            if mode == "rr-n2":  # each agent asks its two nearest neighbours in view
                assert len(line["requests"]) == sum(min(2, len(nbrs)) for nbrs in in_view)
            if mode == "none":
                assert line["requests"] == []
        if mode == "dcc":
            assert record["avg_requests"] > 0, "the lively policy should request someone"
        for k, case in enumerate(cases):  # the traced actions replay in the world
            world = MAPFWorld(*case)
            for line in (line for line in lines if line["case"] == k):
                assert line["positions"] == world.positions.tolist()
                world.step(line["actions"])


def test_per_agent_form_gives_the_batched_trace(tmp_path: Path, lively_policy: Path, crowded_set: Path) -> None:
    batched, batched_lines = run_learned(lively_policy, crowded_set, tmp_path / "b", "--cases", "1")
    per_agent, per_agent_lines = run_learned(lively_policy, crowded_set, tmp_path / "p", "--cases", "1",
                                             "--form", "per-agent")
    assert per_agent["form"] == "per-agent" and batched["form"] == "batched"
    assert per_agent["per_case"] == batched["per_case"]
    assert per_agent_lines == batched_lines


def test_learned_policy_starts_from_zero_state(lively_policy: Path, crowded_set: Path) -> None:
    policy = evaluate.LearnedPolicy(str(lively_policy), None, None)
    assert policy.comm_mode == "dcc"  # the policy file's own mode by default
    world = MAPFWorld(*testsets.load(crowded_set)[0])
    policy.reset(world)
    policy.act(world)
    assert policy._hidden.abs().sum() > 0
    policy.reset(MAPFWorld(*testsets.load(crowded_set)[1]))
    assert policy._hidden.shape == (12, 256) and not policy._hidden.any()


def test_learned_policy_in_worker_processes(tmp_path: Path, lively_policy: Path, crowded_set: Path) -> None:
    out = tmp_path / "pool.json"
    done = dcc_eval("--policy", str(lively_policy), "--test-set", str(crowded_set), "--workers", "2",
                    "--json", str(out), "--trace", str(tmp_path / "pool.jsonl"), "--max-steps", str(LEARNED_MAX_STEPS))
    assert done.returncode == 0, done.stderr
    in_process, lines = run_learned(lively_policy, crowded_set, tmp_path / "one")
    assert json.loads(out.read_text())["per_case"] == in_process["per_case"]
    assert read_trace(tmp_path / "pool.jsonl") == lines


def test_policy_with_another_observation_shape_is_rejected(tmp_path: Path, lively_policy: Path,
                                                           tiny_sets: list[Path], capsys) -> None:
    import torch

    from dcc_core.policy import METADATA_FILE

    extra = {METADATA_FILE: ""}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # torch.jit.load's deprecation notice
        module = torch.jit.load(str(lively_policy), _extra_files=extra)
    metadata = json.loads(extra[METADATA_FILE])
    metadata["obs_shape"] = [6, 11, 11]
    other = tmp_path / "other_shape.pt"
    module.save(str(other), _extra_files={METADATA_FILE: json.dumps(metadata)})
    code, err = run_main(capsys, ["--policy", str(other), "--test-set", str(tiny_sets[0])])
    assert code != 0 and err.count("\n") == 1
    assert "expects observations of shape [6, 11, 11]" in err


def test_authors_state_dict_runs_like_the_exported_policy(tmp_path: Path, crowded_set: Path,
                                                          lively_policy: Path) -> None:
    """dcc-eval --policy takes a state_dict in the authors' format (their 128000.pth) as well."""
    import torch

    from dcc_core.policy.model import DCCNet, make_lively

    torch.save(make_lively(DCCNet(), seed=3).state_dict(), tmp_path / "128000.pth")
    _, from_pth = run_learned(tmp_path / "128000.pth", crowded_set, tmp_path / "pth", "--form", "per-agent")
    _, from_pt = run_learned(lively_policy, crowded_set, tmp_path / "pt", "--form", "per-agent")
    assert from_pth == from_pt and any(rec["requests"] for rec in from_pt)
