"""Per-agent form vs batched form, the TorchScript policy file, and cross-process determinism."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import torch

from dcc_core.policy import (
    METADATA_FILE,
    DCCPolicy,
    Policy,
    export_policy,
    load_any_policy,
    load_policy,
    per_agent_step,
    policy_metadata,
)
from dcc_core.policy.model import COMM_MODES, DCCNet, make_lively
from tests.test_model import StepInputs, world_states

Q_TOLERANCE = 1e-5
# Hidden states are compared more loosely: with lively weights the encoder's features reach ~17, and
# conv kernels chosen for batch 1 vs batch n round them differently by ~1e-5 before the GRU.
HIDDEN_TOLERANCE = 5e-5
NEAR_TIE = 1e-5
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def lively_net() -> DCCNet:
    return make_lively(DCCNet().eval(), seed=3)


@pytest.fixture(scope="module")
def policy_file(lively_net: DCCNet, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_policy(lively_net, tmp_path_factory.mktemp("policy") / "lively.pt", comm_mode="dcc")


@pytest.fixture(scope="module")
def policy(policy_file: Path) -> Policy:
    return load_policy(policy_file)


def _top_two_gap(q: torch.Tensor) -> torch.Tensor:
    top = q.topk(2, dim=-1).values
    return top[..., 0] - top[..., 1]


def _temporary_gaps(net: DCCNet, inputs: StepInputs, i: int) -> torch.Tensor:
    """Top-two Q gaps of agent i's causal-unit decisions (raw observation and each masked copy)."""
    offsets = inputs.positions - inputs.positions[i]
    nbrs = [j for j in range(len(offsets)) if j != i and int(offsets[j].abs().max()) <= 4]
    copies = inputs.obs[i].repeat(len(nbrs) + 1, 1, 1, 1)
    for slot, j in enumerate(nbrs, start=1):
        copies[slot, 0, offsets[j, 0] + 4, offsets[j, 1] + 4] = 0
    h = net.recurrent(net.encode(copies, inputs.last_act[i].expand(len(copies), 5)),
                      inputs.hidden[i].expand(len(copies), 256))
    return _top_two_gap(net.q_values(h))


@dataclass
class Agreement:
    states: int = 0
    requests: int = 0
    actions: set[int] = field(default_factory=set)
    worst_q_diff: float = 0.0
    near_ties: list[str] = field(default_factory=list)


def compare_forms(net: DCCNet, policy: Policy, inputs: StepInputs, comm_mode: str, report: Agreement) -> None:
    """Assert that the two forms agree on this state, or that a near-tie explains where they do not."""
    with torch.no_grad():
        actions, q, requests, hidden = net.step(inputs.obs, inputs.last_act, inputs.positions, inputs.hidden,
                                                comm_mode)
        actions_pa, q_pa, requests_pa, hidden_pa = per_agent_step(
            policy, inputs.obs, inputs.last_act, inputs.positions, inputs.hidden, comm_mode)
        report.states += 1
        if not torch.equal(requests, requests_pa):
            differing = {p for p in map(tuple, requests.tolist())} ^ {p for p in map(tuple, requests_pa.tolist())}
            for i in sorted({p[0] for p in differing}):
                gap = float(_temporary_gaps(net, inputs, i).min())
                assert gap < NEAR_TIE, f"request sets of agent {i} differ without a near-tie (gap {gap:.2e})"
                report.near_ties.append(f"requests of agent {i} (temporary top-two gap {gap:.1e})")
            return  # downstream of a flipped request nothing needs to agree
        diff = float((q - q_pa).abs().max()) if len(q) else 0.0
        report.worst_q_diff = max(report.worst_q_diff, diff)
        assert diff <= Q_TOLERANCE, f"Q differs by {diff:.2e}"
        assert torch.allclose(hidden, hidden_pa, atol=HIDDEN_TOLERANCE, rtol=0)
        for i in torch.nonzero(actions != actions_pa).flatten().tolist():
            gap = float(_top_two_gap(q[i]))
            assert gap < NEAR_TIE, f"action of agent {i} differs without a near-tie (gap {gap:.2e})"
            report.near_ties.append(f"action of agent {i} (top-two gap {gap:.1e})")
        report.requests += len(requests)
        report.actions |= set(actions.tolist())


@pytest.mark.parametrize("comm_mode", COMM_MODES)
def test_per_agent_form_agrees_with_batched_form(lively_net: DCCNet, policy: Policy, comm_mode: str) -> None:
    report = Agreement()
    for seed, map_size, num_agents in ((10, 12, 16), (11, 20, 32)):
        for inputs in world_states(lively_net, seed, map_size, num_agents, steps=4, comm_mode=comm_mode):
            compare_forms(lively_net, policy, inputs, comm_mode, report)
    if report.near_ties:
        warnings.warn(f"{comm_mode}: near-ties explained {len(report.near_ties)} disagreement(s): "
                      f"{'; '.join(report.near_ties)}", stacklevel=1)
    assert report.states == 8
    assert len(report.actions) >= 4  # agents really move, in several directions
    if comm_mode == "none":
        assert report.requests == 0
    else:
        assert report.requests >= 10
    print(f"{comm_mode}: {report.states} states, {report.requests} requests, worst |dQ| {report.worst_q_diff:.1e}")


def test_default_init_agrees_too(tmp_path: Path) -> None:
    torch.manual_seed(0)
    net = DCCNet().eval()
    policy = load_policy(export_policy(net, tmp_path / "default.pt"))
    report = Agreement()
    for inputs in world_states(net, seed=12, map_size=12, num_agents=12, steps=2):
        compare_forms(net, policy, inputs, "dcc", report)
    assert report.states == 2


def test_scripted_policy_is_bit_identical_to_eager(lively_net: DCCNet, policy: Policy) -> None:
    eager = DCCPolicy("dcc")
    eager.load_state_dict(lively_net.state_dict())
    eager.eval()
    for inputs in world_states(lively_net, seed=13, map_size=12, num_agents=14, steps=3):
        scripted_out = per_agent_step(policy, inputs.obs, inputs.last_act, inputs.positions, inputs.hidden)
        eager_out = per_agent_step(eager, inputs.obs, inputs.last_act, inputs.positions, inputs.hidden)
        assert all(torch.equal(a, b) for a, b in zip(scripted_out, eager_out, strict=True))


def test_shared_weights_map_one_file_and_keep_the_outputs_bit_identical(policy_file: Path, policy: Policy,
                                                                       lively_net: DCCNet, tmp_path: Path) -> None:
    first, second = load_policy(policy_file), load_policy(policy_file)
    path = first.share_weights(tmp_path / "shm")
    assert second.share_weights(tmp_path / "shm") == path and len(list((tmp_path / "shm").iterdir())) == 1
    for inputs in world_states(lively_net, seed=17, map_size=12, num_agents=12, steps=3):
        args = (inputs.obs, inputs.last_act, inputs.positions, inputs.hidden)
        private, shared = per_agent_step(policy, *args), per_agent_step(second, *args)
        assert all(torch.equal(a, b) for a, b in zip(private, shared, strict=True))
    # One file, mapped shared: a change through one policy's tensors is seen by the other's.
    weight = next(second.module.parameters())
    before = float(weight.view(-1)[0])
    weight.view(-1)[0] = before + 1.0
    after = float(weight.view(-1)[0])
    assert after != before and float(next(first.module.parameters()).view(-1)[0]) == after


def test_per_agent_weights_stay_out_of_the_state_dict_and_follow_the_weights(lively_net: DCCNet, policy: Policy,
                                                                             policy_file: Path) -> None:
    # the authors' keys and nothing else, in the eager module and in the file
    keys = set(DCCNet().state_dict())
    assert set(policy.state_dict()) == keys
    eager = DCCPolicy("dcc")
    eager.load_state_dict(lively_net.state_dict())
    assert set(eager.state_dict()) == keys
    inputs = next(world_states(lively_net, seed=16, map_size=12, num_agents=12, steps=1))
    args = (inputs.obs, inputs.last_act, inputs.positions, inputs.hidden)
    expected = per_agent_step(policy, *args)
    # a file loaded without dcc_core (no prepare_per_agent call) lays the weights out on its first call
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        raw = torch.jit.load(str(policy_file))
    assert not raw.is_prepared()
    assert all(torch.equal(a, b) for a, b in zip(per_agent_step(raw, *args), expected, strict=True))
    # load_state_dict drops the layout of the old weights
    eager.eval()
    per_agent_step(eager, *args)
    eager.load_state_dict(make_lively(DCCNet(), seed=4).state_dict())
    fresh = DCCPolicy("dcc")
    fresh.load_state_dict(make_lively(DCCNet(), seed=4).state_dict())
    fresh.eval()
    assert all(torch.equal(a, b) for a, b in zip(per_agent_step(eager, *args), per_agent_step(fresh, *args),
                                                 strict=True))


SHIPPED_POLICY = ROOT / "models" / "dcc_policy.pt"


@pytest.mark.skipif(not SHIPPED_POLICY.is_file(), reason="no shipped policy file")
def test_a_shipped_file_and_its_re_export_give_the_same_bits(tmp_path: Path) -> None:
    # The shipped file runs the kernels' code of the dcc_core that wrote it; re-exported, the same
    # weights run this dcc_core's: the per-agent outputs must not change by a bit, shared weights included.
    shipped = load_policy(SHIPPED_POLICY)
    net = DCCNet().eval()
    net.load_state_dict(shipped.state_dict())
    again = load_policy(export_policy(net, tmp_path / "again.pt", comm_mode=shipped.comm_mode))
    shipped.share_weights(tmp_path / "shm")
    requests = 0
    for inputs in world_states(net, seed=18, map_size=12, num_agents=24, steps=6):
        args = (inputs.obs, inputs.last_act, inputs.positions, inputs.hidden, "dcc")
        old, new = per_agent_step(shipped, *args), per_agent_step(again, *args)
        assert all(torch.equal(a, b) for a, b in zip(old, new, strict=True))
        requests += len(new[2])
    assert requests > 0  # the messages' kernels ran too


def test_per_agent_functions_edge_cases(policy: Policy, lively_net: DCCNet) -> None:
    inputs = next(world_states(lively_net, seed=14, map_size=12, num_agents=6, steps=1))
    none_offsets = torch.zeros(0, 2, dtype=torch.long)
    e, mask = policy.propose(inputs.obs[0], inputs.last_act[0], none_offsets, inputs.hidden[0])
    assert e.shape == (256,) and mask.shape == (0,) and mask.dtype == torch.bool
    e1 = policy.answer(e, torch.zeros(0, 256), none_offsets)
    assert torch.equal(e1, e)  # nobody requested: e1 = e
    action, q, hidden_next = policy.decide(e1, torch.zeros(0, 256), none_offsets)
    assert torch.equal(hidden_next, e1) and action == int(q.argmax())
    assert torch.allclose(q, lively_net.q_values(e1[None])[0], atol=1e-6)
    # bool observations, int32 offsets (what a robot's numpy arrays give) are accepted
    e_bool, _ = policy.propose(inputs.obs[0].bool(), inputs.last_act[0], torch.tensor([[1, 0]], dtype=torch.int32),
                               inputs.hidden[0], "rr-n2")
    assert e_bool.shape == (256,)
    # rr-n2 from offsets only: nearest two, ties by position in the (ascending-id) list
    _, rr_mask = policy.propose(inputs.obs[0], inputs.last_act[0], torch.tensor([[2, 2], [0, 1], [1, 0], [-1, 0]]),
                                inputs.hidden[0], "rr-n2")
    assert rr_mask.tolist() == [False, True, True, False]


@pytest.mark.parametrize("call, message", [
    (lambda p: p.propose(torch.zeros(6, 9, 8), torch.zeros(5), torch.zeros(0, 2, dtype=torch.long), torch.zeros(256)),
     "obs must have shape"),
    (lambda p: p.propose(torch.zeros(6, 9, 9), torch.zeros(5), torch.tensor([[5, 0]]), torch.zeros(256)),
     "within the field of view"),
    (lambda p: p.propose(torch.zeros(6, 9, 9), torch.zeros(5), torch.zeros(0, 2, dtype=torch.long), torch.zeros(256),
                         "broadcast"), "comm_mode must be one of"),
    (lambda p: p.answer(torch.zeros(256), torch.zeros(2, 256), torch.zeros(1, 2, dtype=torch.long)),
     "request offsets must have shape"),
    (lambda p: p.decide(torch.zeros(256), torch.zeros(1, 128), torch.zeros(1, 2, dtype=torch.long)),
     "reply messages must have shape"),
    (lambda p: p.step_batched(torch.zeros(3, 6, 9, 9), torch.zeros(3, 5), torch.zeros(3, 2), torch.zeros(3, 256)),
     "positions must be an integer"),
])
def test_policy_methods_reject_bad_input_in_one_line(policy: Policy, call, message: str) -> None:
    with pytest.raises(ValueError, match=message) as error:
        call(policy)
    assert "\n" not in str(error.value)


def test_policy_file_records_metadata(policy_file: Path, policy: Policy) -> None:
    assert (policy.comm_mode, policy.version, policy.obs_shape, policy.hidden_size) == ("dcc", 1, (6, 9, 9), 256)
    extra = {METADATA_FILE: ""}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        module = torch.jit.load(str(policy_file), _extra_files=extra)  # what a robot without dcc_core does
    assert json.loads(extra[METADATA_FILE]) == policy_metadata("dcc")
    assert hasattr(module, "propose") and hasattr(module, "step_batched")


def test_export_and_load_emit_no_warnings(lively_net: DCCNet, tmp_path: Path) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        load_policy(export_policy(lively_net, tmp_path / "quiet.pt", comm_mode="rr-n2"))
    assert [str(w.message) for w in caught] == []


def _save_with_metadata(path: Path, metadata: dict) -> Path:
    scripted = torch.jit.script(DCCPolicy("dcc"))
    scripted.save(str(path), _extra_files={METADATA_FILE: json.dumps(metadata)})
    return path


@pytest.mark.parametrize("make, message", [
    (lambda d: d / "absent.pt", "does not exist"),
    (lambda d: (d / "junk.pt").write_bytes(b"not a zip at all") and d / "junk.pt", "not a TorchScript policy file"),
    (lambda d: torch.save(DCCNet().state_dict(), d / "sd.pth") or d / "sd.pth", "dcc-import-checkpoint"),
    (lambda d: torch.jit.script(torch.nn.Linear(2, 2)).save(str(d / "lin.pt")) or d / "lin.pt",
     "not a DCC policy"),
    (lambda d: _save_with_metadata(d / "v9.pt", {**policy_metadata("dcc"), "version": 9}), "format version 9"),
    (lambda d: _save_with_metadata(d / "obs.pt", {**policy_metadata("dcc"), "obs_shape": [6, 11, 11]}),
     "observations of shape"),
])
def test_load_policy_refuses_in_one_line(tmp_path: Path, make, message: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        path = make(tmp_path)
    with pytest.raises(ValueError, match=message) as error:
        load_policy(path)
    assert "\n" not in str(error.value)


def test_load_any_policy_converts_a_state_dict(lively_net: DCCNet, policy: Policy, tmp_path: Path) -> None:
    torch.save(lively_net.state_dict(), tmp_path / "authors_format.pth")
    converted = load_any_policy(tmp_path / "authors_format.pth", comm_mode="rr-n2")
    assert converted.comm_mode == "rr-n2"
    inputs = next(world_states(lively_net, seed=15, map_size=12, num_agents=10, steps=1))
    args = (inputs.obs, inputs.last_act, inputs.positions, inputs.hidden, "dcc")
    assert all(torch.equal(a, b) for a, b in zip(converted.step_batched(*args), policy.step_batched(*args),
                                                 strict=True))
    assert load_any_policy(policy.path).comm_mode == "dcc"


ROLLOUT_SCRIPT = """
import hashlib, sys
import numpy as np, torch
from dcc_core.data.instances import random_instance
from dcc_core.policy import configure_determinism, load_policy, per_agent_step
from dcc_core.world.mapf import MAPFWorld
configure_determinism(1)
policy = load_policy(sys.argv[1])
if sys.argv[2] == "other-history":  # a robot's policy has seen other shapes before; must not matter
    gen = torch.Generator().manual_seed(1)
    for k in (3, 0, 7, 1):
        offsets = torch.ones(k, 2, dtype=torch.long)
        e, _ = policy.propose(torch.rand(6, 9, 9, generator=gen), torch.zeros(5), offsets,
                              torch.rand(256, generator=gen), "dcc")
        policy.answer(e, torch.rand(k, 256, generator=gen), -offsets)
        policy.decide(e, torch.rand(k, 256, generator=gen), -offsets)
grid, starts, goals = random_instance(np.random.default_rng(21), 14, 20, 0.3)
world = MAPFWorld(grid, starts, goals)
hidden = torch.zeros(20, 256)
digest, requests = hashlib.sha256(), 0
for _ in range(6):
    obs, last_act = world.observe()
    actions, q, pairs, hidden = per_agent_step(policy, torch.from_numpy(obs), torch.from_numpy(last_act),
                                               torch.from_numpy(world.positions), hidden, "dcc")
    for t in (actions, q, pairs, hidden):
        digest.update(t.numpy().tobytes())
    requests += len(pairs)
    world.step(actions.numpy())
print(digest.hexdigest(), requests)
"""


def test_per_agent_step_is_bit_identical_across_processes(policy_file: Path) -> None:
    def run(history: str) -> tuple[str, int]:
        out = subprocess.run([sys.executable, "-c", ROLLOUT_SCRIPT, str(policy_file), history],
                             capture_output=True, text=True, timeout=120, cwd=ROOT, check=True)
        digest, requests = out.stdout.split()
        return digest, int(requests)

    first, second = run("fresh"), run("other-history")
    assert first[1] > 0  # the rollout communicates, so messages are part of what is hashed
    assert first == second
    # (With 2 intra-op threads the bits can differ: an agent with many neighbours encodes a batch big
    # enough for oneDNN to split; hence configure_determinism fixes the thread count.)
