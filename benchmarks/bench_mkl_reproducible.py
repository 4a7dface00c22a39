"""What MKL's reproducibility mode costs: the networks' products with ``MKL_CBWR=AVX2``
(what ``import mmprl_rl`` sets) against MKL's default kernels (``MKL_CBWR=""``).

Each mode runs in its own process (MKL reads the variable once, at its first call), the
two alternating ``--repeats`` times, one torch thread. Timed per robot:

* ``eval``: one lockstep evaluation step's forward, ``k`` actors on one observation each
  (:class:`~mmprl_rl.sim.evaluation.StackedActor`);
* ``update``: a forward and backward pass of ``n`` actors and critics on a batch of 256
  (:mod:`mmprl_rl.agents.batched`, the DDPG update's products).

Usage::

    python benchmarks/bench_mkl_reproducible.py
    python benchmarks/bench_mkl_reproducible.py --repeats 5
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

CHILD = r"""
import json, sys, time
import mmprl_rl  # keeps the MKL_CBWR this process was started with
import torch
from tensordict import TensorDict
from mmprl_rl.agents.batched import BatchedActor, BatchedCritic, to_compute_layout
from mmprl_rl.networks import ActorNet, CriticNet, build_actor, domain_network
from mmprl_rl.sim.evaluation import StackedActor

torch.set_num_threads(1)
torch.manual_seed(0)


def best_of(fn, calls):
    for _ in range(calls // 10 + 1):
        fn()
    times = []
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        times.append((time.perf_counter() - start) / calls)
    return sorted(times)[2]


def stacked(nets):
    entries = [{**dict(n.named_parameters()), **dict(n.named_buffers())} for n in nets]
    return to_compute_layout({k: torch.stack([e[k].detach() for e in entries]).requires_grad_(
        entries[0][k].is_floating_point() and entries[0][k].ndim > 0) for k in entries[0]})


out = {}
for domain, k, n in (("walker2d", 24, 8), ("hexapod", 16, 8)):
    config = domain_network(domain)
    actors = [build_actor(config) for _ in range(k)]
    params = TensorDict.stack([TensorDict.from_module(a) for a in actors])
    policy = StackedActor(actors[0], params)
    obs = torch.randn(k, config.obs_dim)
    out[f"{domain} eval (k={k})"] = best_of(lambda: policy(obs), 2000)

    actor, critic = BatchedActor(config), BatchedCritic(config)
    a_params = stacked([ActorNet(config) for _ in range(n)])
    c_params = stacked([CriticNet(config) for _ in range(n)])
    batch = torch.randn(n, 256, config.obs_dim)

    def update():
        q = critic(c_params, batch, actor(a_params, batch))
        q.sum().backward()

    out[f"{domain} update (n={n}, batch 256)"] = best_of(update, 20)
print(json.dumps(out))
"""


def run(mode: str) -> dict[str, float]:
    env = {**os.environ, "MKL_CBWR": mode}
    proc = subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True,
                          text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="alternating runs a mode")
    args = parser.parse_args()
    times: dict[str, dict[str, list[float]]] = {"": {}, "AVX2": {}}
    for _ in range(args.repeats):
        for mode in times:
            for name, value in run(mode).items():
                times[mode].setdefault(name, []).append(value)
    print(f"{'step':38s} {'MKL default':>12s} {'MKL_CBWR=AVX2':>14s} {'ratio':>6s}")
    for name in times[""]:
        default = statistics.median(times[""][name])
        fixed = statistics.median(times["AVX2"][name])
        print(f"{name:38s} {default * 1e6:10.1f}us {fixed * 1e6:12.1f}us "
              f"{fixed / default:6.2f}")


if __name__ == "__main__":
    main()
