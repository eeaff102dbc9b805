"""The central shield's group rule (``dcc_core.planning.shield.GroupStall``): agents that take turns on their goals.

The hand-built instance is a room two cells wide and four long (no obstacles), three agents:

    B C      agent 0 (A) goes to a, agent 1 (B) to b, agent 2 (C) to c
    a .
    b A
    . c

Each agent prefers the move that lowers its BFS distance to its goal (ties by action order). Under the world's
rules alone (no shield) the same preferences finish in 4 steps. Under CS-PIBT, PIBT's first joint move leaves A
on b and B on a, one above the other in the left column; from there the two take turns on their goals for ever
(period 4: A pushes B up and stands on a, B pushes A down, A pushes B ..., B on b), and C waits on its goal. Each
touches its goal every four steps, so the per-agent rescue (an agent off its goal not closer to it than ever
before for R steps) never fires, and the episode runs to its limit: the shield makes the case worse than no shield.
The group rule sees it (the count on goal stays at 2 of 3 while agents leave their goals) and the rescue ends it.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from dcc_core.planning.shield import DEFAULT_RESCUE_AFTER, CSPIBTShield, GroupStall
from dcc_core.world.grid import ACTIONS, NUM_ACTIONS
from dcc_core.world.mapf import MAPFWorld

from .conftest import ROOT, VENV_PYTHON, load_script

LIMIT = 256  # the paper's step limit on small maps

ROOM = np.zeros((4, 2), dtype=np.int64)
STARTS = np.array([[2, 1], [0, 0], [0, 1]])
GOALS = np.array([[1, 0], [2, 0], [3, 1]])  # a and b: adjacent cells of the left column


def shortest_path_q(grid: np.ndarray, dist: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Q values: minus the BFS distance to goal after each action (moves off the map or into walls the worst)."""
    q = np.full((len(positions), NUM_ACTIONS), -1e6)
    for i, (x, y) in enumerate(positions.tolist()):
        for a, (dx, dy) in enumerate(ACTIONS.tolist()):
            u, w = x + dx, y + dy
            if 0 <= u < grid.shape[0] and 0 <= w < grid.shape[1] and grid[u, w] == 0:
                q[i, a] = -float(dist[i, u, w])
    return q


def episode(shield: CSPIBTShield | None) -> tuple[bool, int, np.ndarray]:
    """(all on goal, steps, on-goal mask per step before each move) through ``MAPFWorld``; the preferred actions
    go to the world as they are without a shield, through it with one (its moves must never collide)."""
    world = MAPFWorld(ROOM, STARTS, GOALS, LIMIT)
    masks = []
    while not world.done and world.t < LIMIT:
        masks.append(world.on_goal())
        q = shortest_path_q(ROOM, world.goal_distances, world.positions)
        actions = q.argmax(axis=1) if shield is None else shield(world.positions, q)
        result = world.step(actions)
        assert shield is None or not result.collided.any()
    masks.append(world.on_goal())
    return world.done, world.t, np.array(masks)


def test_unshielded_the_room_finishes_in_four_steps() -> None:
    assert episode(None)[:2] == (True, 4)


def test_without_the_group_rule_two_agents_take_turns_on_their_goals_forever() -> None:
    shield = CSPIBTShield(ROOM, GOALS, rescue_after=DEFAULT_RESCUE_AFTER, group_rescue=False)
    done, steps, masks = episode(shield)
    assert not done and steps == LIMIT
    assert shield.rescues == 0  # the per-agent rule never sees it
    late = masks[-100:]
    # A and B each come back to their goals again and again, never both at once; C stays on its goal.
    assert late[:, 0].sum() >= 20 and late[:, 1].sum() >= 20
    assert not (late[:, 0] & late[:, 1]).any() and late[:, 2].all()


def test_with_the_group_rule_the_rescue_ends_the_livelock() -> None:
    shield = CSPIBTShield(ROOM, GOALS, rescue_after=DEFAULT_RESCUE_AFTER)
    done, steps, _ = episode(shield)
    assert done and steps < 2 * DEFAULT_RESCUE_AFTER
    assert shield.rescues == 1 and shield.rescued_steps > 0


def test_group_stall_counts_agents_on_goal_at_the_same_time() -> None:
    turns = GroupStall(4)  # two agents taking turns on their goals
    assert [turns.update(m) for m in [[1, 0], [0, 1]] * 4] == [False] * 4 + [True] * 4
    turns.restart()  # a new window: another 4 steps before the next stall
    assert [turns.update(m) for m in [[1, 0], [0, 1]] * 3] == [False] * 3 + [True] * 3
    walking = GroupStall(4)  # nobody leaves a goal: a group still on its way is not stalled
    assert not any(walking.update(m) for m in [[1, 0]] * 10)
    rising = GroupStall(4)  # a departure, but the count passes its best again
    masks = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 1, 0], [1, 1, 0], [1, 0, 1], [1, 1, 1]]
    assert not any(rising.update(m) for m in masks)
    assert not any(GroupStall(0).update(m) for m in [[1, 0], [0, 1]] * 10)  # 0: never
    left_long_ago = GroupStall(3)  # one departure, then a long flat count: stalled only while it is recent
    assert [left_long_ago.update(m) for m in [[1, 1], [1, 0]] + [[1, 0]] * 4] == [False] * 3 + [True, False, False]
    with pytest.raises(ValueError, match="after must be >= 0"):
        GroupStall(-1)
    with pytest.raises(ValueError, match=r"on_goal must have shape \(2,\)"):
        left_long_ago.update(np.zeros(3, dtype=bool))


def record(test_set: str, successes: list[bool]) -> dict:
    return {"test_set": test_set, "cases": len(successes),
            "per_case": [{"case": i, "success": s, "steps": 10 if s else 256, "requests": 0}
                         for i, s in enumerate(successes)]}


def test_the_guard_lists_cases_the_unshielded_policy_solves_and_the_shield_does_not() -> None:
    guard = load_script("shield_guard")
    plain = [record("s1", [True, True, False]), record("s2", [True])]
    shielded = [record("s1", [True, False, True]), record("s2", [True])]
    sets = guard.compare(plain, shielded)
    assert [s["regressions"] for s in sets] == [[{"case": 1, "unshielded_steps": 10, "shielded_steps": 256}], []]
    assert [s["shield_only"] for s in sets] == [[2], []]


def test_the_guard_on_two_cases_of_a_40x40_set(tmp_path: Path) -> None:
    test_set = ROOT / "data" / "testsets" / "40length_4agents_0.3density.pth.gz"
    out = tmp_path / "guard.json"
    done = subprocess.run([str(VENV_PYTHON), str(ROOT / "scripts" / "shield_guard.py"), "--cases", "2",
                           "--workers", "1", "--no-progress", "--json", str(out), str(test_set)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout.splitlines()[-1].startswith("shield_guard: cs-pibt: 0 cases the unshielded policy solves "
                                                   "and the shield does not, over 2 cases of 1 set")
    report = json.loads(out.read_text())
    assert report["shield"] == "cs-pibt" and report["regressions"] == 0 and report["cases"] == 2
    assert [s["cases"] for s in report["sets"]] == [2] and report["sets"][0]["regressions"] == []
    bad = subprocess.run([str(VENV_PYTHON), str(ROOT / "scripts" / "shield_guard.py"), "--cases", "0"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "positive integer" in bad.stderr
