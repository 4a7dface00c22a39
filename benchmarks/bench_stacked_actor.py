"""Cost of one lockstep evaluation step's forward pass: ``baddbmm`` against ``torch.vmap``.

:class:`~mmprl_rl.sim.evaluation.StackedActor` maps ``k`` observations to ``k`` actions of
``k`` different actors, once per control step of every evaluation episode (the agents'
candidates, the iso+line children, re-evaluation, M-BOA). It runs the project's
``ActorNet`` as one ``baddbmm`` a layer on the stacked weights and any other
architecture through ``torch.vmap(functional_call)``; this benchmark times both on the
same parameters, in the same process, one thread (the evaluations run beside the agents'
training on a 2-core machine), and prints the ratio.

Usage::

    python benchmarks/bench_stacked_actor.py                 # Walker2D and hexapod actors
    python benchmarks/bench_stacked_actor.py --k 8 24 48 --calls 2000
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict

from mmprl_rl.networks import build_actor, domain_network
from mmprl_rl.sim.evaluation import StackedActor


def seconds_per_call(actor: StackedActor, obs: torch.Tensor, calls: int) -> float:
    """Median over 5 repeats of the mean time of one call."""
    for _ in range(20):
        actor(obs)
    times = []
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(calls):
            actor(obs)
        times.append((time.perf_counter() - start) / calls)
    return sorted(times)[2]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--domains", nargs="+", default=["walker2d", "hexapod"])
    parser.add_argument("--k", nargs="+", type=int, default=[8, 24],
                        help="actors evaluated in lockstep (8: the agents' candidates; "
                             "24: 8 children x 3 episodes)")
    parser.add_argument("--calls", type=int, default=1000)
    args = parser.parse_args()
    if args.calls < 1 or min(args.k) < 1:
        parser.error(f"--calls and --k must be >= 1, got {args.calls} and {args.k}")
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, 1 thread; microseconds per call (k actors, one "
          f"observation each)")
    print(f"{'domain':<9} {'k':>4} {'vmap':>9} {'baddbmm':>9} {'ratio':>6}")
    for domain in args.domains:
        cfg = domain_network(domain)
        for k in args.k:
            torch.manual_seed(0)
            actors = [build_actor(cfg).module for _ in range(k)]
            params = TensorDict.stack([TensorDict.from_module(a) for a in actors])
            obs = torch.randn(k, cfg.obs_dim)
            vmapped = seconds_per_call(StackedActor(actors[0], params, batched=False), obs,
                                       args.calls)
            batched = seconds_per_call(StackedActor(actors[0], params), obs, args.calls)
            print(f"{domain:<9} {k:>4} {vmapped * 1e6:>9.1f} {batched * 1e6:>9.1f} "
                  f"{vmapped / batched:>6.2f}")


if __name__ == "__main__":
    main()
