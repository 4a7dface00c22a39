"""Map updates per second of MMPRL map creation: the QD loop against a baseline.

    python -m benchmarks.bench_map_creation --domain walker2d --rounds 3
    python -m benchmarks.bench_map_creation --domain hexapod --rounds 2 --preset paper
    python -m benchmarks.bench_map_creation --domain walker2d --against 97d6abe --repeats 3

Each side does the same work per map update: one iteration of one agent (collect
``steps_per_iteration`` env steps with exploration noise, one block of DDPG updates, one
noise-free evaluation episode) and the map insert. Timed: ``--rounds`` rounds of
:meth:`QDLoop.step` after one untimed warm-up round.

Baselines, measured in the same invocation:

* default: the straightforward TorchRL loop, one agent at a time (the test suite's
  reference TorchRL ``DDPGLoss`` agent, ``tests/reference_ddpg.py``; a ``Collector`` over one
  env; evaluation in one env);
* ``--against REV``: the same rounds at commit ``REV``, from a git worktree of it: its
  QD loop, or for a commit before the QD loop its map-creation driver
  (``MapCreation.run_round``); each side in its own process, alternating ``--repeats``
  times; printed: every rate, the medians and new / old. Each side runs its own
  ``--preset``, so compare commits whose preset does the same work per round.

Also printed: the ratio to the paper's rate (Walker2D 321,000 updates in 9 days =
0.41/s; hexapod 61,000 in 2 weeks = 0.050/s).
"""

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PAPER_RATE = {"walker2d": 321_000 / (9 * 86400), "hexapod": 61_000 / (14 * 86400)}
SMALL_BUFFER = 100_000  # the paper preset's DDPG, with a buffer that fits a laptop

# The old driver's API (before the QD loop), run inside a worktree of --against.
OLD_SNIPPET = """
import json, sys, tempfile, time
import torch
torch.set_num_threads(1)
from mmprl_rl.map_creation import MapCreation, map_creation_preset
domain, preset, rounds, buffer = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
overrides = {}
if preset == "paper":
    overrides = {"ddpg_overrides": {"buffer_size": buffer}}
config = map_creation_preset(domain, preset, **overrides)
with tempfile.TemporaryDirectory() as tmp:
    run = MapCreation(config, out_dir=tmp, tensorboard=False)
    run.run_round()
    start = time.perf_counter()
    for _ in range(rounds):
        run.run_round()
    rate = rounds * config.num_agents / (time.perf_counter() - start)
    run.backend.close()
print(json.dumps({"rate": rate}))
"""


def bench_loop(domain: str, preset: str, rounds: int) -> float:
    """Map updates/s of this tree's QD loop with the MMPRL emitter."""
    from mmprl_rl.presets import preset as get_preset
    from mmprl_rl.qd import QDLoop

    config = get_preset("mmprl", domain, preset)
    if preset == "paper":
        config = config.replace(emitter=config.emitter.replace(
            ddpg=config.emitter.ddpg.replace(buffer_size=SMALL_BUFFER)))
    with tempfile.TemporaryDirectory() as tmp:
        loop = QDLoop(config, out_dir=tmp, tensorboard=False)
        loop.step()  # warm-up round (buffers, allocation)
        start = time.perf_counter()
        for _ in range(rounds):
            loop.step()
        rate = rounds * config.emitter.num_agents / (time.perf_counter() - start)
        loop.emitter.close()
    return rate


def bench_one_at_a_time(domain: str, preset: str, iterations: int) -> float:
    """Iterations/s of one TorchRL-DDPGLoss agent, collector and evaluation at a time."""
    from tensordict import TensorDict
    from torchrl.collectors import Collector
    from torchrl.envs.utils import ExplorationType

    from domains.common import load_domain
    from mmprl_rl.networks import domain_network
    from mmprl_rl.presets import preset as get_preset
    from mmprl_rl.sim.envs import make_dm_env, make_env
    from mmprl_rl.sim.evaluation import evaluate_actors
    from tests.reference_ddpg import DDPGAgent

    config = get_preset("mmprl", domain, preset)
    ddpg = config.emitter.ddpg
    if preset == "paper":
        ddpg = ddpg.replace(buffer_size=SMALL_BUFFER)
    agent = DDPGAgent(ddpg, domain_network(domain), seed=config.seed)
    collector = Collector(lambda: make_env(domain, scenario=config.scenario,
                                           **config.task_kwargs),
                          agent.exploration_policy,
                          frames_per_batch=config.emitter.steps_per_iteration,
                          total_frames=-1, exploration_type=ExplorationType.RANDOM,
                          auto_register_policy_transforms=False)
    eval_env = make_dm_env(domain, scenario=config.scenario, seed=1, **config.task_kwargs)
    module = load_domain(domain)
    batches = iter(collector)

    def one_iteration():
        agent.observe(next(batches))
        if agent.ready():
            agent.train_block()
        params = TensorDict.stack([agent.snapshot()["actor"]])
        evaluate_actors(agent.actor, params, [eval_env], module)

    one_iteration()  # warm-up
    start = time.perf_counter()
    for _ in range(iterations):
        one_iteration()
    collector.shutdown()
    return iterations / (time.perf_counter() - start)


def bench_old(rev: str, domain: str, preset: str, rounds: int) -> float:
    """Map updates/s of commit ``rev``, in a subprocess inside a worktree of it.

    A commit with the QD loop (``mmprl_rl/qd``) is timed with its own :func:`bench_loop`;
    an older one with its map-creation driver (``OLD_SNIPPET``).
    """
    tree = Path(tempfile.gettempdir()) / f"mmprl_bench_{rev}"
    if not tree.exists():
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), rev],
                       check=True, capture_output=True)
    if (tree / "mmprl_rl" / "qd").is_dir():
        return bench_new_subprocess(domain, preset, rounds, root=tree)
    out = subprocess.run([sys.executable, "-c", OLD_SNIPPET, domain, preset, str(rounds),
                          str(SMALL_BUFFER)], cwd=tree, check=True, capture_output=True,
                         text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])["rate"]


def bench_new_subprocess(domain: str, preset: str, rounds: int, *, root: Path = ROOT
                         ) -> float:
    """Map updates/s of the QD loop of the tree at ``root``, in a subprocess."""
    code = ("import torch; torch.set_num_threads(1); import benchmarks.bench_map_creation as b; "
            f"print(b.bench_loop({domain!r}, {preset!r}, {rounds}))")
    out = subprocess.run([sys.executable, "-c", code], cwd=root, check=True,
                         capture_output=True, text=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    import torch

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--domain", default="walker2d", choices=sorted(PAPER_RATE))
    parser.add_argument("--preset", default="demo", choices=["smoke", "demo", "paper"])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--against", default=None, metavar="REV",
                        help="compare with the map-creation driver of this commit")
    parser.add_argument("--repeats", type=int, default=3, help="with --against")
    args = parser.parse_args()
    torch.set_num_threads(1)
    paper = PAPER_RATE[args.domain]
    print(f"{args.domain} preset={args.preset}, {args.rounds} timed rounds")
    if args.against:
        old, new = [], []
        for _ in range(args.repeats):  # alternate, so slow drifts hit both sides
            old.append(bench_old(args.against, args.domain, args.preset, args.rounds))
            new.append(bench_new_subprocess(args.domain, args.preset, args.rounds))
        mo, mn = statistics.median(old), statistics.median(new)
        print(f"  {args.against} driver:  " + "  ".join(f"{r:.3f}" for r in old)
              + f"  median {mo:.3f} map updates/s")
        print("  QD loop (this tree): " + "  ".join(f"{r:.3f}" for r in new)
              + f"  median {mn:.3f} map updates/s")
        print(f"  new / old = {mn / mo:.3f}; paper's rate {paper:.3f}/s -> "
              f"{mn / paper:.1f}x the paper")
        return
    loop = bench_loop(args.domain, args.preset, args.rounds)
    single = bench_one_at_a_time(args.domain, args.preset, args.rounds)
    print(f"  one agent at a time (TorchRL loop): {single:8.3f} map updates/s")
    print(f"  QD loop, MMPRL emitter (batched):   {loop:8.3f} map updates/s "
          f"({loop / single:.2f}x the one-at-a-time loop)")
    print(f"  paper's rate: {paper:.3f}/s -> QD loop = {loop / paper:.1f}x the paper")


if __name__ == "__main__":
    main()
