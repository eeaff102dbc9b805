#!/usr/bin/env python
"""Benchmark the DCC decision step on one CPU thread: batched form, per-agent form, authors' algorithm.

For each agent count, world states come from a short rollout (40x40 maps, density 0.3; 80x80 from 128
agents on, the paper's settings) under two weight sets: ``default`` (PyTorch init: almost no
communication) and ``lively`` (``make_lively``: agents move and request each other). Per setting:

- ``batched``: ``DCCNet.step`` (= the policy file's ``step_batched``);
- ``authors``: a re-implementation of the authors' batched algorithm (observations repeated n x n,
  a Python loop for the row offsets, dense n x n attention) with the same weights, as a same-machine
  reference for the published ~26 ms at 64 agents;
- ``per-agent``: ``per_agent_step`` on the loaded TorchScript policy (wall time, routing included) and
  the sum of the time spent inside propose / answer / decide (what the robots compute in total);
- per-agent latencies: propose with 0, 2, 4, 8 neighbours, answer with 1 and 4 requests, decide with
  0 and 2 replies.

Every figure is the median of ``--runs`` timed repetitions after one warm-up, under
``torch.inference_mode`` (as ``dcc-eval`` runs both forms). The ``compute / batched`` column is the sum of
per-agent work over the batched step; the design target for it is at most 2x (``PER_AGENT_LIMIT``),
checked in the last line.

    .venv/bin/python scripts/bench_model.py --runs 7
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from dcc_core.data.instances import random_instance
from dcc_core.policy import Policy, export_policy, load_policy, per_agent_step
from dcc_core.policy.model import DCCNet, make_lively
from dcc_core.world.mapf import MAPFWorld

AUTHORS_MS_AT_64 = 26.0  # authors' batched code, 64 agents, one thread, untrained weights (published figure)
PER_AGENT_LIMIT = 2.0  # the sum of per-agent work for a step must stay within 2x of the batched form


@dataclass(frozen=True)
class BenchConfig:
    agents: tuple[int, ...] = (4, 8, 16, 32, 64, 128)
    runs: int = 7
    warmup_steps: int = 5  # rollout steps before the measured state (non-trivial hidden states)
    seed: int = 0
    lively_seed: int = 3


@dataclass
class Row:
    weights: str
    agents: int
    fov_pairs: int
    requests: int
    batched_ms: float
    authors_ms: float
    per_agent_ms: float
    per_agent_sum_ms: float
    batched_wall_ms: float


def median_ms(fn: Callable[[], object], runs: int, clock: Callable[[], float] = time.thread_time) -> float:
    """Median over runs after one warm-up. Default clock: this thread's CPU time, which is what one
    intra-op thread spends and is robust to other processes competing for the cores; pass
    ``time.perf_counter`` for wall time."""
    fn()
    times = []
    for _ in range(runs):
        start = clock()
        fn()
        times.append(clock() - start)
    return 1000.0 * statistics.median(times)


def world_state(net: DCCNet, cfg: BenchConfig, num_agents: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    map_size = 40 if num_agents <= 64 else 80
    grid, starts, goals = random_instance(np.random.default_rng([cfg.seed, num_agents]), map_size, num_agents, 0.3)
    world = MAPFWorld(grid, starts, goals)
    hidden = net.initial_hidden(num_agents)
    for _ in range(cfg.warmup_steps + 1):
        obs, last_act = world.observe()
        state = (torch.from_numpy(obs).float(), torch.from_numpy(last_act), torch.from_numpy(world.positions), hidden)
        actions, _, _, hidden = net.step(*state)
        world.step(actions.numpy())
    return state


def _dense_round(layer: torch.nn.Module, x: Tensor, rel: Tensor, sends: Tensor) -> Tensor:
    """The authors' formulation: all n x n keys/values, one-hot positions, masked softmax over senders."""
    n = len(x)
    normed = layer.norm(x)
    near = rel.clamp(-4, 4)
    onehot = torch.nn.functional.one_hot((near[..., 0] + 4) + 9 * (near[..., 1] + 4), 81).float()
    message_in = torch.cat([normed.repeat_interleave(n, 0).view(n, n, -1), layer.position_embeddings(onehot)], -1)
    key = layer.message_key(message_in).view(n, n, 4, 32)
    value = layer.message_value(message_in).view(n, n, 4, 32)
    query = layer.hidden_query(normed).view(1, n, 4, 32)
    score = ((query * key).sum(-1) / 32 ** 0.5).masked_fill(~sends[..., None], torch.finfo().min)
    updated = layer.update(layer.head_agg((score.softmax(0)[..., None] * value).sum(0).reshape(n, 128)), x)
    return torch.where(sends.any(0)[:, None], updated, x)


def authors_style_step(net: DCCNet, obs: Tensor, last_act: Tensor, positions: Tensor, hidden: Tensor) -> Tensor:
    """Same decisions as DCCNet.step, computed the way the authors' batched code does it."""
    n = len(obs)
    rel = positions[None, :, :] - positions[:, None, :]
    in_view = (rel.abs() <= 4).all(2)
    idx = torch.arange(n)
    in_view[idx, idx] = False
    test_mask = in_view.clone()
    test_mask[idx, idx] = True
    counts = test_mask.sum(1)
    origin = torch.zeros(n, dtype=torch.long)
    for i in range(n - 1):  # row offsets of each agent's raw observation, as the authors compute them
        origin[i + 1] = test_mask[i, i:].sum() + test_mask[i + 1, :i + 1].sum() + origin[i]
    test_obs = obs.repeat_interleave(n, 0).view(n, n, 6, 9, 9)[test_mask]
    cells = rel[test_mask] + 4
    test_obs[torch.arange(len(test_obs)), 0, cells[:, 0], cells[:, 1]] = 0
    h_all = net.recurrent(torch.cat([net.obs_encoder(test_obs), last_act.repeat_interleave(counts, 0)], 1),
                          hidden.repeat_interleave(counts, 0))
    h = h_all[origin]
    temporary = torch.full((n, n), -1, dtype=torch.long)
    temporary[test_mask] = net.q_values(h_all).argmax(1)
    requests = in_view & (temporary != temporary[idx, idx][:, None])
    if requests.any():
        h = _dense_round(net.comm.request_comm, h, rel, requests)
        h = _dense_round(net.comm.reply_comm, h, rel, requests.T)
    return net.q_values(h).argmax(1)


def timed_per_agent(policy: Policy, state: tuple[Tensor, ...]) -> float:
    """CPU seconds spent inside propose/answer/decide during one per_agent_step (routing excluded)."""
    spent = [0.0]

    def timing(method: Callable) -> Callable:
        def wrapped(*args: object) -> object:
            start = time.thread_time()
            out = method(*args)
            spent[0] += time.thread_time() - start
            return out
        return wrapped

    class Timed:
        fov_radius = policy.fov_radius
        propose = staticmethod(timing(policy.propose))
        answer = staticmethod(timing(policy.answer))
        decide = staticmethod(timing(policy.decide))

    per_agent_step(Timed(), *state)
    return spent[0]


def bench_steps(cfg: BenchConfig, weights: str, net: DCCNet, policy: Policy) -> list[Row]:
    rows = []
    for n in cfg.agents:
        state = world_state(net, cfg, n)
        obs, last_act, positions, hidden = state
        actions, _, requests, _ = net.step(*state)
        if not torch.equal(authors_style_step(net, *state), actions):  # only possible at a near-tie
            print(f"  note: authors-style actions differ from DCCNet.step at n={n} ({weights})", file=sys.stderr)
        rel = positions[None] - positions[:, None]
        fov_pairs = int((rel.abs().amax(-1) <= 4).sum() - n)
        per_agent_sum = statistics.median(timed_per_agent(policy, state) for _ in range(cfg.runs))
        rows.append(Row(weights, n, fov_pairs, len(requests),
                        median_ms(lambda s=state: net.step(*s), cfg.runs),
                        median_ms(lambda s=state: authors_style_step(net, *s), cfg.runs),
                        median_ms(lambda s=state: per_agent_step(policy, *s), cfg.runs),
                        1000.0 * per_agent_sum,
                        median_ms(lambda s=state: net.step(*s), cfg.runs, time.perf_counter)))
        print(f"  {weights} n={n}: batched {rows[-1].batched_ms:.2f} ms", file=sys.stderr)
    return rows


def bench_latency(policy: Policy, runs: int) -> list[tuple[str, float]]:
    gen = torch.Generator().manual_seed(0)
    obs = (torch.rand(6, 9, 9, generator=gen) < 0.3).float()
    last_act = torch.zeros(5)
    hidden = torch.randn(256, generator=gen).tanh()
    ring = torch.tensor([[0, 1], [1, 0], [0, -1], [-1, 0], [1, 1], [-1, -1], [2, -3], [-4, 4]])
    rows = []
    with torch.inference_mode():
        for k in (0, 2, 4, 8):
            offsets = ring[:k]
            obs_k = obs.clone()
            obs_k[0, offsets[:, 0] + 4, offsets[:, 1] + 4] = 1.0  # the neighbours are visible
            rows.append((f"propose, {k} neighbours",
                         median_ms(lambda o=obs_k, f=offsets: policy.propose(o, last_act, f, hidden, "dcc"), runs)))
        e = torch.randn(256, generator=gen).tanh()
        for r in (1, 4):
            msgs = torch.randn(r, 256, generator=gen).tanh()
            rows.append((f"answer, {r} request(s)",
                         median_ms(lambda m=msgs, f=ring[:r]: policy.answer(e, m, f), runs)))
        for c in (0, 2):
            msgs = torch.randn(c, 256, generator=gen).tanh()
            rows.append((f"decide, {c} replies",
                         median_ms(lambda m=msgs, f=ring[:c]: policy.decide(e, m, f), runs)))
    return rows


STREAMED_LAYERS = (("conv1", "conv1", 49), ("conv2", "conv2", 25), ("conv3", "conv3", 9), ("conv4", "conv4", 1),
                   ("GRU input map", "gru_obs", 1), ("GRU hidden map", "gru_hidden", 1))
# (name, field of the per-agent encoder layout, rows)


def bench_weight_streaming(policy: Policy, runs: int, copies: int = 8) -> list[tuple[str, float, int, float, float]]:
    """Each GEMM of a ``propose`` without neighbours, on its own: with its weights hot (the same matrix
    again: in L2 when it fits) and cold (cycling through ``copies`` copies, so that each call reads its
    weights from L3 as a ``propose`` does: together they are larger than L2). Rows (name, MB, rows, hot
    us, cold us)."""
    encoder = policy.module.per_agent_weights.encoder
    rows = []
    for name, field, m in STREAMED_LAYERS:
        operand = getattr(encoder, field)
        weight, bias = (operand.weight, operand.bias) if hasattr(operand, "bias") else (operand, None)
        hot, cold = _linear_hot_cold(weight, bias, m, runs * 200, copies)
        rows.append((name, weight.numel() * 4 / 1e6, m, 1000 * hot, 1000 * cold))
    return rows


def _linear_hot_cold(weight: Tensor, bias: Tensor | None, rows: int, runs: int, copies: int) -> tuple[float, float]:
    mats = [weight.clone() for _ in range(copies)]  # clone keeps the per-agent (in, out)-contiguous strides
    x = torch.randn(rows, weight.shape[1])
    turn = iter(range(10**12))
    hot = median_ms(lambda: torch.nn.functional.linear(x, mats[0], bias), runs)
    cold = median_ms(lambda: torch.nn.functional.linear(x, mats[next(turn) % copies], bias), runs)
    return hot, cold


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--agents", type=int, nargs="+", default=list(BenchConfig.agents))
    parser.add_argument("--runs", type=int, default=BenchConfig.runs)
    parser.add_argument("--seed", type=int, default=BenchConfig.seed)
    args = parser.parse_args(argv)
    if args.runs < 1 or min(args.agents) < 1:
        print("bench_model: error: --runs and --agents must be positive", file=sys.stderr)
        return 1
    cfg = BenchConfig(agents=tuple(args.agents), runs=args.runs, seed=args.seed)
    torch.set_num_threads(1)
    torch.manual_seed(cfg.seed)
    default_net = DCCNet().eval()
    lively_net = make_lively(DCCNet().eval(), cfg.lively_seed)
    rows: list[Row] = []
    with tempfile.TemporaryDirectory() as tmp, torch.inference_mode():
        policies = {name: load_policy(export_policy(net, Path(tmp) / f"{name}.pt"))
                    for name, net in (("default", default_net), ("lively", lively_net))}
        latency = bench_latency(policies["lively"], cfg.runs)
        streaming = bench_weight_streaming(policies["lively"], cfg.runs)
        for name, net in (("default", default_net), ("lively", lively_net)):
            rows += bench_steps(cfg, name, net, policies[name])

    print(f"DCC decision step, one CPU thread, CPU ms (median of {cfg.runs} runs; torch {torch.__version__})\n")
    print("| weights | agents | FOV pairs | requests | batched | authors-style | per-agent step "
          "| per-agent compute | compute / batched | batched wall |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r.weights} | {r.agents} | {r.fov_pairs} | {r.requests} | {r.batched_ms:.2f} | {r.authors_ms:.2f} "
              f"| {r.per_agent_ms:.2f} | {r.per_agent_sum_ms:.2f} | {r.per_agent_sum_ms / r.batched_ms:.2f} "
              f"| {r.batched_wall_ms:.2f} |")
    print("\n| per-agent call (lively weights, TorchScript) | CPU ms |\n|---|---|")
    for label, ms in latency:
        print(f"| {label} | {ms:.3f} |")
    print("\n| GEMM of a propose without neighbours | weights MB | rows | hot us | cold us | cold GB/s |\n"
          "|---|---|---|---|---|---|")
    for name, mb, m, hot, cold in streaming:
        print(f"| {name} | {mb:.2f} | {m} | {hot:.1f} | {cold:.1f} | {mb * 1e3 / cold:.0f} |")
    cold_sum = sum(cold for *_, cold in streaming)
    print(f"| all six | {sum(mb for _, mb, *_ in streaming):.2f} | | {sum(h for *_, h, _ in streaming):.1f} "
          f"| {cold_sum:.1f} | |")
    for r in rows:
        if r.weights == "default" and r.agents == max(cfg.agents):
            print(f"weight streaming alone, {r.agents} proposes: {r.agents * cold_sum / 1e3:.1f} ms "
                  f"= {r.agents * cold_sum / 1e3 / r.batched_ms:.2f}x the batched step ({r.batched_ms:.2f} ms)")
    at_64 = [r for r in rows if r.agents == 64 and r.weights == "default"]
    if at_64:
        print(f"\nbatched at 64 agents (default weights): {at_64[0].batched_ms:.1f} ms; authors-style on this machine "
              f"{at_64[0].authors_ms:.1f} ms; published authors' figure {AUTHORS_MS_AT_64:.0f} ms")
    ratios = [r.per_agent_sum_ms / r.batched_ms for r in rows]
    over = [f"{r.weights} n={r.agents} ({q:.2f})" for r, q in zip(rows, ratios, strict=True) if q > PER_AGENT_LIMIT]
    print(f"sum of per-agent work / batched: {min(ratios):.2f}-{max(ratios):.2f} (limit {PER_AGENT_LIMIT:.0f}x); "
          + (f"over the limit: {', '.join(over)}" if over else "all within the limit"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
