"""Where a map-creation round's time goes: collection, updates, evaluation.

    python benchmarks/profile_map_creation_round.py walker2d
    python benchmarks/profile_map_creation_round.py hexapod
    python benchmarks/profile_map_creation_round.py walker2d --cprofile

Runs three rounds of the MMPRL emitter's local backend on the domain's ``demo`` preset and
prints the seconds each part of one round took (8 agents: 8 map updates a round). With
``--cprofile`` it then profiles one collection batch and prints the top functions.
"""

import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")


def main(domain: str, cprofile: bool = False) -> None:
    import torch

    from mmprl_rl.emitters import LocalBackend
    from mmprl_rl.presets import preset
    from mmprl_rl.sim.evaluation import evaluate_median_episodes

    torch.set_num_threads(1)
    backend = LocalBackend(preset("mmprl", domain, "demo"))
    for _ in range(3):
        t0 = time.perf_counter()
        batch = next(backend._batches)
        t1 = time.perf_counter()
        backend.ensemble.observe(batch)
        if backend.ensemble.ready():
            backend.ensemble.train_block()
        t2 = time.perf_counter()
        _, result = evaluate_median_episodes(
            backend._actor_template, backend.ensemble.actor_params, backend.eval_env.envs,
            backend.domain, episodes=backend.episodes)
        t3 = time.perf_counter()
        print(f"{domain}: collect {t1 - t0:.2f} s ({batch.numel() / (t1 - t0):.0f} frames/s)"
              f"  updates {t2 - t1:.2f} s  evaluation {t3 - t2:.2f} s "
              f"({int(result.steps.sum())} steps)")
    if cprofile:
        import cProfile
        import pstats

        profiler = cProfile.Profile()
        profiler.enable()
        next(backend._batches)
        profiler.disable()
        pstats.Stats(profiler).sort_stats("cumulative").print_stats(25)
    backend.close()


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    main(args[0] if args else "walker2d", cprofile="--cprofile" in sys.argv)
