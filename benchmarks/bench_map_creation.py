"""Map updates per second of MMPRL map creation, against a one-agent-at-a-time loop.

    python benchmarks/bench_map_creation.py --domain walker2d --rounds 3
    python benchmarks/bench_map_creation.py --domain hexapod --rounds 2 --preset paper

Both sides do the same work per map update: one iteration of one agent (collect
``steps_per_iteration`` env steps with exploration noise, one block of DDPG updates, one
noise-free evaluation episode). The baseline is the straightforward TorchRL loop: one
:class:`~mmprl_rl.agents.DDPGAgent` at a time, a ``Collector`` over one env, evaluation in
one env. The local backend runs all agents at once (stacked parameters, one batched env).
Printed: map updates/s of each, their ratio, and the ratio to the paper's rate (Walker2D
321,000 updates in 9 days = 0.41/s; hexapod 61,000 in 2 weeks = 0.050/s).
"""

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

PAPER_RATE = {"walker2d": 321_000 / (9 * 86400), "hexapod": 61_000 / (14 * 86400)}


def bench_local(config, rounds: int) -> float:
    from mmprl_rl.map_creation import LocalBackend

    backend = LocalBackend(config)
    backend.run_iteration({})  # warm-up round (buffers, allocation)
    start = time.perf_counter()
    for _ in range(rounds):
        backend.run_iteration({})
    backend.close()
    return rounds * config.num_agents / (time.perf_counter() - start)


def bench_one_at_a_time(config, iterations: int) -> float:
    from tensordict import TensorDict
    from torchrl.collectors import Collector
    from torchrl.envs.utils import ExplorationType

    from mmprl_rl.agents import DDPGAgent, ddpg_preset
    from mmprl_rl.envs import load_domain, make_dm_env, make_env
    from mmprl_rl.evaluation import evaluate_actors
    from mmprl_rl.networks import NETWORK_PRESETS

    domain = load_domain(config.domain)
    net = NETWORK_PRESETS[config.domain]
    ddpg = ddpg_preset(config.ddpg_preset, **config.ddpg_overrides)
    agent = DDPGAgent(ddpg, net, seed=config.seed)
    collector = Collector(lambda: make_env(config.domain, scenario=config.scenario,
                                           **config.task_kwargs),
                          agent.exploration_policy, frames_per_batch=config.steps_per_iteration,
                          total_frames=-1, exploration_type=ExplorationType.RANDOM,
                          auto_register_policy_transforms=False)
    eval_env = make_dm_env(config.domain, scenario=config.scenario, seed=1,
                           **config.task_kwargs)
    batches = iter(collector)

    def one_iteration():
        agent.observe(next(batches))
        if agent.ready():
            agent.train_block()
        params = TensorDict.stack([agent.snapshot()["actor"]])
        evaluate_actors(agent.actor, params, [eval_env], domain)

    one_iteration()  # warm-up
    start = time.perf_counter()
    for _ in range(iterations):
        one_iteration()
    collector.shutdown()
    return iterations / (time.perf_counter() - start)


def main() -> None:
    import torch

    from mmprl_rl.map_creation import map_creation_preset

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--domain", default="walker2d", choices=sorted(PAPER_RATE))
    parser.add_argument("--preset", default="paper", help="map-creation preset")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = map_creation_preset(args.domain, args.preset)
    if args.preset == "paper":  # the paper's DDPG, but a buffer that fits a laptop
        config = map_creation_preset(args.domain, args.preset,
                                     ddpg_overrides={"buffer_size": 100_000})
    local = bench_local(config, args.rounds)
    single = bench_one_at_a_time(config, args.rounds)
    paper = PAPER_RATE[args.domain]
    print(f"{args.domain} preset={args.preset} agents={config.num_agents} "
          f"steps/iteration={config.steps_per_iteration} "
          f"ddpg={config.ddpg_preset} {config.ddpg_overrides}")
    print(f"  one agent at a time (TorchRL loop): {single:8.3f} map updates/s")
    print(f"  local backend (all agents batched): {local:8.3f} map updates/s "
          f"({local / single:.2f}x the one-at-a-time loop)")
    print(f"  paper's rate: {paper:.3f}/s -> local backend = {local / paper:.1f}x the paper")


if __name__ == "__main__":
    main()
