"""DCCNet: the authors' shapes and keys, and the batched step against a dense, loop-based reference.

The reference below follows the authors' formulation literally (all-pairs attention over n x n with a
mask, one-hot position vectors through ``position_embeddings``, one encoder call per masked copy),
so it checks the vectorised padded-neighbour implementation by a different route.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from dcc_core.data.instances import random_instance
from dcc_core.policy.model import COMM_MODES, NUM_PARAMETERS, DCCNet, count_parameters, make_lively
from dcc_core.world.mapf import MAPFWorld

Q_TOLERANCE = 1e-5


EXPECTED_SHAPES: dict[str, tuple[int, ...]] = {
    "obs_encoder.0.weight": (64, 6, 3, 3), "obs_encoder.0.bias": (64,),
    "obs_encoder.2.weight": (128, 64, 3, 3), "obs_encoder.2.bias": (128,),
    "obs_encoder.4.weight": (192, 128, 3, 3), "obs_encoder.4.bias": (192,),
    "obs_encoder.6.weight": (256, 192, 3, 3), "obs_encoder.6.bias": (256,),
    "recurrent.weight_ih": (768, 261), "recurrent.weight_hh": (768, 256),
    "recurrent.bias_ih": (768,), "recurrent.bias_hh": (768,),
    "adv.weight": (5, 256), "adv.bias": (5,), "state.weight": (1, 256), "state.bias": (1,),
}
for _layer in ("request_comm", "reply_comm"):
    EXPECTED_SHAPES.update({
        f"comm.{_layer}.norm.weight": (256,), f"comm.{_layer}.norm.bias": (256,),
        f"comm.{_layer}.position_embeddings.weight": (16, 81), f"comm.{_layer}.position_embeddings.bias": (16,),
        f"comm.{_layer}.message_key.weight": (128, 272), f"comm.{_layer}.message_key.bias": (128,),
        f"comm.{_layer}.message_value.weight": (128, 272), f"comm.{_layer}.message_value.bias": (128,),
        f"comm.{_layer}.hidden_query.weight": (128, 256), f"comm.{_layer}.hidden_query.bias": (128,),
        f"comm.{_layer}.head_agg.weight": (128, 128), f"comm.{_layer}.head_agg.bias": (128,),
        f"comm.{_layer}.update.weight_ih": (768, 128), f"comm.{_layer}.update.weight_hh": (768, 256),
        f"comm.{_layer}.update.bias_ih": (768,), f"comm.{_layer}.update.bias_hh": (768,),
    })


@dataclass
class StepInputs:
    obs: torch.Tensor  # (n, 6, 9, 9) float
    last_act: torch.Tensor  # (n, 5)
    positions: torch.Tensor  # (n, 2) long
    hidden: torch.Tensor  # (n, 256)


def world_states(net: DCCNet, seed: int, map_size: int, num_agents: int, steps: int,
                 comm_mode: str = "dcc") -> Iterator[StepInputs]:
    """Inputs of consecutive steps of a real episode driven by ``net`` (hidden states carried over)."""
    grid, starts, goals = random_instance(np.random.default_rng(seed), map_size, num_agents, 0.3)
    world = MAPFWorld(grid, starts, goals)
    hidden = net.initial_hidden(num_agents)
    for _ in range(steps):
        obs, last_act = world.observe()
        inputs = StepInputs(torch.as_tensor(obs, dtype=torch.float32), torch.as_tensor(last_act),
                            torch.as_tensor(world.positions), hidden)
        yield inputs
        actions, _, _, hidden = net.step(inputs.obs, inputs.last_act, inputs.positions, hidden, comm_mode)
        world.step(actions.numpy())


@pytest.fixture(scope="module")
def lively_net() -> DCCNet:
    return make_lively(DCCNet().eval(), seed=3)


def _fov(positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    rel = positions[None, :, :] - positions[:, None, :]  # rel[i, j] = pos_j - pos_i
    fov = (rel.abs().amax(-1) <= 4) & ~torch.eye(len(positions), dtype=torch.bool)
    return rel, fov


def reference_requests(net: DCCNet, inputs: StepInputs, comm_mode: str) -> torch.Tensor:
    obs, last_act, positions, hidden = inputs.obs, inputs.last_act, inputs.positions, inputs.hidden
    n = len(obs)
    rel, fov = _fov(positions)
    request = torch.zeros((n, n), dtype=torch.bool)
    if comm_mode == "dcc":
        def temporary_action(i: int, observation: torch.Tensor) -> int:
            latent = torch.cat([net.obs_encoder(observation[None]), last_act[i:i + 1]], 1)
            return int(net.q_values(net.recurrent(latent, hidden[i:i + 1])).argmax())
        for i in range(n):
            raw_action = temporary_action(i, obs[i])
            for j in torch.nonzero(fov[i]).flatten().tolist():
                masked = obs[i].clone()
                masked[0, rel[i, j, 0] + 4, rel[i, j, 1] + 4] = 0
                request[i, j] = temporary_action(i, masked) != raw_action
    elif comm_mode == "rr-n2":
        for i in range(n):
            candidates = sorted(torch.nonzero(fov[i]).flatten().tolist(),
                                key=lambda j: (int((rel[i, j] ** 2).sum()), j))
            request[i, candidates[:2]] = True
    return request


def reference_step(net: DCCNet, inputs: StepInputs, comm_mode: str) -> tuple[torch.Tensor, torch.Tensor]:
    """-> (q (n,5), request mask (n,n)) computed the authors' dense way."""
    rel, _ = _fov(inputs.positions)
    request = reference_requests(net, inputs, comm_mode)
    e = net.recurrent(torch.cat([net.obs_encoder(inputs.obs), inputs.last_act], 1), inputs.hidden)

    def dense_round(layer: torch.nn.Module, x: torch.Tensor, sends: torch.Tensor) -> torch.Tensor:
        n = len(x)  # sends[s, r]: s sends to r; the key of s at r uses pos_r - pos_s = rel[s, r]
        normed = layer.norm(x)
        near = rel.clamp(-4, 4)  # pairs outside the FOV are masked out anyway
        onehot = F.one_hot((near[..., 0] + 4) + 9 * (near[..., 1] + 4), 81).float()
        message_in = torch.cat([normed[:, None, :].expand(n, n, 256), layer.position_embeddings(onehot)], -1)
        key = layer.message_key(message_in).view(n, n, 4, 32)
        value = layer.message_value(message_in).view(n, n, 4, 32)
        query = layer.hidden_query(normed).view(1, n, 4, 32)
        score = ((query * key).sum(-1) / math.sqrt(32)).masked_fill(~sends[..., None], torch.finfo().min)
        aggregated = (score.softmax(0)[..., None] * value).sum(0).reshape(n, 128)
        updated = layer.update(layer.head_agg(aggregated), x)
        return torch.where(sends.any(0)[:, None], updated, x)

    e1 = dense_round(net.comm.request_comm, e, request)
    e2 = dense_round(net.comm.reply_comm, e1, request.T)
    return net.q_values(e2), request


def test_parameter_count_and_state_dict_layout() -> None:
    net = DCCNet()
    assert count_parameters(net) == NUM_PARAMETERS == 1_976_646
    shapes = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    assert shapes == EXPECTED_SHAPES


def test_lively_weights_move_agents_and_make_them_request() -> None:
    # Why make_lively exists: at PyTorch's default scale the argmax hardly depends on the observation.
    net = make_lively(DCCNet().eval(), seed=3)
    requests, actions, changed_by_messages = 0, set(), 0
    with torch.no_grad():
        for inputs in world_states(net, seed=1, map_size=16, num_agents=20, steps=6):
            a, _, r, _ = net.step(inputs.obs, inputs.last_act, inputs.positions, inputs.hidden)
            silent, _, _, _ = net.step(inputs.obs, inputs.last_act, inputs.positions, inputs.hidden, "none")
            requests += len(r)
            actions |= set(a.tolist())
            changed_by_messages += int((a != silent).sum())
    assert requests >= 5 and len(actions) >= 4 and changed_by_messages >= 2


def test_make_lively_is_deterministic() -> None:
    a = make_lively(DCCNet(), seed=7).state_dict()
    b = make_lively(DCCNet(), seed=7).state_dict()
    c = make_lively(DCCNet(), seed=8).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(a["adv.weight"], c["adv.weight"])


@pytest.mark.parametrize("comm_mode", COMM_MODES)
def test_step_matches_dense_reference(lively_net: DCCNet, comm_mode: str) -> None:
    total_requests = 0
    with torch.no_grad():
        for inputs in world_states(lively_net, seed=2, map_size=14, num_agents=16, steps=4, comm_mode=comm_mode):
            actions, q, requests, hidden_next = lively_net.step(
                inputs.obs, inputs.last_act, inputs.positions, inputs.hidden, comm_mode)
            q_ref, request_ref = reference_step(lively_net, inputs, comm_mode)
            assert torch.equal(requests, torch.nonzero(request_ref))
            assert torch.allclose(q, q_ref, atol=Q_TOLERANCE, rtol=0)
            assert torch.equal(actions, q.argmax(1))
            assert torch.allclose(lively_net.q_values(hidden_next), q, atol=Q_TOLERANCE, rtol=0)
            total_requests += len(requests)
    if comm_mode == "none":
        assert total_requests == 0
    else:
        assert total_requests > 0


def test_requests_are_sorted_pairs_within_fov(lively_net: DCCNet) -> None:
    for inputs in world_states(lively_net, seed=4, map_size=12, num_agents=20, steps=3):
        _, _, requests, _ = lively_net.step(inputs.obs, inputs.last_act, inputs.positions, inputs.hidden)
        pairs = [tuple(p) for p in requests.tolist()]
        assert pairs == sorted(pairs)
        _, fov = _fov(inputs.positions)
        assert all(fov[i, j] for i, j in pairs)


def test_rr_n2_picks_two_nearest_fov_neighbours_ties_by_id() -> None:
    net = DCCNet().eval()
    positions = torch.tensor([
        [10, 10],  # 0: 1, 2, 3 at distance^2 1 -> the two lowest ids
        [10, 11],  # 1: 0 at 1, then 2 and 3 tie at 2 -> 2
        [11, 10],  # 2
        [9, 10],   # 3
        [14, 14],  # 4: 1 and 2 at 25, 0 at 32; 3 at (-5, -4) is outside the FOV
        [20, 10],  # 5: 6 at (5, 0) is nearer than 7 at (4, 4) but outside the FOV -> only 7
        [25, 10],  # 6: only 7 in the FOV
        [24, 14],  # 7: 6 at 17, 5 at 32
        [35, 35],  # 8: alone
    ])
    n = len(positions)
    _, _, requests, _ = net.step(torch.zeros(n, 6, 9, 9), torch.zeros(n, 5), positions, torch.zeros(n, 256),
                                 "rr-n2")
    by_requester: dict[int, list[int]] = {}
    for i, j in requests.tolist():
        by_requester.setdefault(i, []).append(j)
    assert by_requester == {0: [1, 2], 1: [0, 2], 2: [0, 1], 3: [0, 1], 4: [1, 2], 5: [7], 6: [7], 7: [5, 6]}


def test_forward_batch_pads_environments_of_different_sizes(lively_net: DCCNet) -> None:
    steps = [next(world_states(lively_net, seed=s, map_size=12, num_agents=n, steps=1)) for s, n in ((5, 9), (6, 14))]
    n_max = 14
    batch: dict[str, list[torch.Tensor]] = {"obs": [], "last_act": [], "positions": [], "hidden": [], "mask": []}
    for inputs in steps:
        pad = n_max - len(inputs.obs)
        batch["obs"].append(F.pad(inputs.obs, (0, 0, 0, 0, 0, 0, 0, pad), value=1.0))
        batch["last_act"].append(F.pad(inputs.last_act, (0, 0, 0, pad)))
        # Padding agents stand on top of real ones: they must still be ignored.
        batch["positions"].append(torch.cat([inputs.positions, inputs.positions[:pad]]))
        batch["hidden"].append(F.pad(inputs.hidden, (0, 0, 0, pad)))
        batch["mask"].append(torch.arange(n_max) < len(inputs.obs))
    stacked = {k: torch.stack(v) for k, v in batch.items()}
    with torch.no_grad():
        q, hidden, mask = lively_net.forward_batch(stacked["obs"], stacked["last_act"], stacked["positions"],
                                                   stacked["hidden"], stacked["mask"], None, "dcc")
    for b, inputs in enumerate(steps):
        n = len(inputs.obs)
        _, q_one, requests, hidden_one = lively_net.step(inputs.obs, inputs.last_act, inputs.positions, inputs.hidden)
        assert torch.allclose(q[b, :n], q_one, atol=Q_TOLERANCE, rtol=0)
        assert torch.allclose(hidden[b, :n], hidden_one, atol=Q_TOLERANCE, rtol=0)
        assert torch.equal(torch.nonzero(mask[b]), requests)
        assert not q[b, n:].any() and not hidden[b, n:].any()


def test_forward_sequence_replays_masks_and_backpropagates(lively_net: DCCNet) -> None:
    states = list(world_states(lively_net, seed=7, map_size=12, num_agents=12, steps=4))
    masks = []
    with torch.no_grad():
        for inputs in states:
            _, _, mask = lively_net.forward_batch(inputs.obs[None], inputs.last_act[None], inputs.positions[None],
                                                  inputs.hidden[None])
            masks.append(mask)
    assert sum(int(m.sum()) for m in masks) > 0
    obs = torch.stack([s.obs for s in states])[:, None]
    last_act = torch.stack([s.last_act for s in states])[:, None]
    positions = torch.stack([s.positions for s in states])[:, None]
    request_masks = torch.stack(masks)
    q_seq, hidden_seq, _ = lively_net.forward_sequence(obs, last_act, positions, states[0].hidden[None],
                                                       None, request_masks)
    for t in range(len(states)):
        # The rollout's hidden state of step t+1 is what the sequence carried forward.
        if t + 1 < len(states):
            assert torch.allclose(hidden_seq[t, 0], states[t + 1].hidden, atol=Q_TOLERANCE, rtol=0)
    q_seq.pow(2).sum().backward()
    grads = {name: p.grad for name, p in lively_net.named_parameters()}
    # (keys get no gradient where a receiver has a single sender: its softmax weight is 1)
    for name in ("comm.request_comm.message_value.weight", "comm.reply_comm.message_value.weight",
                 "comm.reply_comm.position_embeddings.weight", "comm.reply_comm.update.weight_hh"):
        assert grads[name] is not None and grads[name].abs().sum() > 0, name
    assert grads["obs_encoder.0.weight"].abs().sum() > 0
    lively_net.zero_grad(set_to_none=True)


@pytest.mark.parametrize("bad, message", [
    ({"obs": torch.zeros(3, 6, 7, 7)}, "obs must have shape"),
    ({"positions": torch.zeros(3, 2)}, "positions must be an integer"),
    ({"hidden": torch.zeros(3, 128)}, "hidden must have shape"),
    ({"last_act": torch.zeros(2, 5)}, "last_act must have shape"),
    ({"comm_mode": "broadcast"}, "comm_mode must be one of"),
])
def test_step_rejects_bad_input(bad: dict, message: str) -> None:
    args = {"obs": torch.zeros(3, 6, 9, 9), "last_act": torch.zeros(3, 5),
            "positions": torch.tensor([[0, 0], [0, 1], [5, 5]]), "hidden": torch.zeros(3, 256), "comm_mode": "none"}
    args.update(bad)
    with pytest.raises(ValueError, match=message):
        DCCNet().step(**args)


def test_replayed_mask_outside_fov_is_refused() -> None:
    positions = torch.tensor([[[0, 0], [0, 9]]])
    mask = torch.tensor([[[False, True], [False, False]]])
    with pytest.raises(ValueError, match="outside the requester's field of view"):
        DCCNet().forward_batch(torch.zeros(1, 2, 6, 9, 9), torch.zeros(1, 2, 5), positions, torch.zeros(1, 2, 256),
                               None, mask)


@pytest.mark.parametrize("seed", [0, 1])
def test_network_fov_mask_is_the_worlds_field_of_view(seed: int) -> None:
    """The batched network's mask (scripted into the policy file) and the world's `fov_neighbours` (what every
    agent's node and the per-agent reference get) name the same neighbours."""
    from dcc_core.world.mapf import fov_neighbours

    rng = np.random.default_rng(seed)
    positions = rng.integers(0, 14, size=(2, 24, 2))
    agent_mask = torch.ones(2, 24, dtype=torch.bool)
    agent_mask[1, 20:] = False  # padding agents of a smaller case in the batch
    mask = DCCNet().fov_mask(torch.from_numpy(positions), agent_mask)
    for b, n in ((0, 24), (1, 20)):
        expected = torch.zeros(24, 24, dtype=torch.bool)
        for i, (ids, _) in enumerate(fov_neighbours(positions[b, :n])):
            expected[i, torch.from_numpy(ids)] = True
        assert torch.equal(mask[b], expected)
