"""Map updates per second of the Ray backend against the local backend, same machine.

    python benchmarks/bench_ray_backend.py --domain walker2d --rounds 3
    python benchmarks/bench_ray_backend.py --domain hexapod --rounds 2

Both run the same rounds of the ``demo`` preset (or ``--preset paper``: 8 agents, 1000
steps per iteration, a block of DDPG updates, an evaluation episode) through the same
QD loop and MMPRL emitter, which insert the candidates into the map; the first round of
each is a warm-up and not timed. The
local backend runs all agents in this process with one torch thread; the Ray backend
starts Ray on this machine and runs each of ``--workers`` (default: 1 and one per CPU)
groups of agents, one torch thread each. With one worker, Ray does the local backend's
work on the same one core plus the transfers: the ratio is Ray's overhead. With one
worker per CPU it is what Ray buys on this machine. Also printed: the bytes a round
sends between the emitter and its workers (what limits the scaling to N machines,
docs/map_creation.md).
"""

import argparse
import os
import pickle
import tempfile
import time
from pathlib import Path


def timed_rounds(run, rounds: int) -> float:
    run.step()  # warm-up: worker start, buffers, allocation
    start = time.perf_counter()
    for _ in range(rounds):
        run.step()
    return rounds * run.config.emitter.num_agents / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--domain", default="walker2d", choices=["walker2d", "hexapod"])
    parser.add_argument("--rounds", type=int, default=3, help="timed rounds per backend")
    parser.add_argument("--preset", default="demo", choices=["demo", "paper"])
    parser.add_argument("--workers", type=int, nargs="+", default=None,
                        help="worker counts to measure (default: 1 and one per CPU)")
    parser.add_argument("--warmup-steps", type=int, default=1000,
                        help="DDPG warm-up, so that every timed round trains")
    args = parser.parse_args()

    import ray
    import torch

    from mmprl_rl.emitters.ray_backend import RayBackend
    from mmprl_rl.presets import preset
    from mmprl_rl.qd import QDLoop

    torch.set_num_threads(1)
    config = preset("mmprl", args.domain, args.preset)
    agents = config.emitter
    ddpg = agents.ddpg.replace(warmup_steps=args.warmup_steps)
    if args.preset == "paper":
        ddpg = ddpg.replace(buffer_size=100_000)  # the paper's DDPG, a laptop's buffer
    config = config.replace(emitter=agents.replace(ddpg=ddpg))
    print(f"{args.domain} {args.preset} preset: {agents.num_agents} agents, "
          f"{agents.steps_per_iteration} steps/iteration, {os.cpu_count()} CPUs")
    with tempfile.TemporaryDirectory() as tmp:
        local = QDLoop(config, out_dir=Path(tmp) / "local", tensorboard=False)
        local_rate = timed_rounds(local, args.rounds)
        local.emitter.close()
        print(f"  local backend (1 process)          {local_rate:6.3f} map updates/s")

        ray.init(include_dashboard=False, log_to_driver=False)
        cpus = int(ray.cluster_resources().get("CPU", 1))
        for workers in args.workers or sorted({1, min(cpus, agents.num_agents)}):
            with RayBackend(config, num_workers=workers) as backend:
                on_ray = QDLoop(config, out_dir=Path(tmp) / f"ray{workers}",
                                emitter=config.emitter.build(config, backend=backend),
                                tensorboard=False)
                ray_rate = timed_rounds(on_ray, args.rounds)
                candidates = backend.run_iteration({})
            print(f"  Ray backend, {workers} worker(s)      {ray_rate:6.3f} map updates/s"
                  f"   ratio Ray / local = {ray_rate / local_rate:.2f}")
        ray.shutdown()
    one = candidates.snapshots[0]
    snapshot_bytes = sum(t.numel() * t.element_size() for t in one.values(True, True))
    reply = len(pickle.dumps(candidates))
    print(f"  per round: each start sent = one snapshot = {snapshot_bytes / 1e6:.3f} MB "
          f"(actor+critic float32); all candidates back = {reply / 1e6:.3f} MB "
          f"({agents.num_agents} snapshots + evaluations, pickled)")


if __name__ == "__main__":
    main()
