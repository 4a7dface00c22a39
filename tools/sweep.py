"""A sweep: map quality per CPU budget, configurations side by side, re-evaluated.

    python tools/sweep.py --domain walker2d --minutes 10 \\
        --variant demo= --variant td3=emitter.ddpg.algorithm=td3
    python tools/sweep.py --domain walker2d --env-steps 2e6 --backend ray \\
        --variant demo= --variant utd05=emitter.ddpg.updates_per_block=500

Each ``--variant NAME=SET[,SET...]`` starts from ``--preset`` (default ``demo``) of the
MMPRL recipe with the ``--set``-style assignments after ``=`` (empty: the preset itself)
and runs the QD loop until ``--minutes`` of wall time or ``--env-steps`` environment
steps, whichever comes first. The variants run one after another in this process (give
each the machine to itself: run nothing heavy beside it).

Printed per variant, and written to ``--out/results.json`` with the per-round curve:
elites, coverage, QD score (offset 0) and the stored best, then the map's ``--top`` best
elites by stored distance re-run for ``--episodes`` fresh episodes each on task seeds the
run never used (:func:`mmprl_rl.sim.reevaluation.reevaluate`): the best median and the mean of the
medians. Stored bests are single episodes and optimistic; the re-evaluated numbers are
the ones to compare.
"""

from __future__ import annotations

import argparse
import json
import re
import resource
import time
from pathlib import Path


def _variant(text: str) -> tuple[str, list[str]]:
    name, sep, sets = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"--variant needs NAME=SET[,SET...], got {text!r}")
    # commas inside [...] belong to a list value: emitter.i_init=[400,400]
    return name, [s for s in re.split(r",(?![^\[]*\])", sets) if s]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--domain", choices=["walker2d", "hexapod"], default="walker2d")
    parser.add_argument("--preset", default="demo")
    parser.add_argument("--variant", type=_variant, action="append", required=True)
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--env-steps", type=float, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--backend", choices=["local", "ray"], default="local")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--top", type=int, default=20)
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--out", type=Path, default=Path("runs/sweep"))
    args = parser.parse_args(argv)

    import torch

    from mmprl_rl.config import apply_overrides
    from mmprl_rl.presets import preset
    from mmprl_rl.qd import QDLoop
    from mmprl_rl.sim.reevaluation import reevaluate

    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    results_path = args.out / "results.json"
    results = json.loads(results_path.read_text()) if results_path.exists() else {}
    budget_s = args.minutes * 60
    configs = {}  # every variant checked before the first one runs
    for name, sets in args.variant:
        try:
            config = apply_overrides(preset("mmprl", args.domain, args.preset), sets)
        except ValueError as err:
            parser.error(f"--variant {name}: {err}")
        configs[name] = config.replace(seed=args.seed, loop=config.loop.replace(
            total_map_updates=10**9, log_every=0, checkpoint_every=0, reevaluate_top=0))
    for name, sets in args.variant:
        config = configs[name]
        emitter = None
        if args.backend == "ray":
            from mmprl_rl.emitters.ray_backend import RayBackend

            def emitter(run, workers=args.workers):
                return run.emitter.build(run, backend=lambda r: RayBackend(
                    r, num_workers=workers))
        out = args.out / name
        loop = QDLoop(config, out_dir=out, emitter=emitter, tensorboard=False)
        curve = []
        start = time.perf_counter()
        try:
            while True:
                report = loop.step()
                curve.append({"wall_s": time.perf_counter() - start,
                              "env_steps": report.env_steps,
                              "map_updates": report.map_updates,
                              "elites": report.num_elites,
                              "best": loop.archive.stats.obj_max})
                if (time.perf_counter() - start >= budget_s or
                        (args.env_steps and report.env_steps >= args.env_steps)):
                    break
        finally:
            loop.emitter.close()
        wall = time.perf_counter() - start
        loop.archive.save(out / "map")
        stats = loop.archive.stats
        fresh = reevaluate(loop.archive, top=args.top, episodes=args.episodes).summary()
        row = {"sets": sets, "wall_s": wall, "env_steps": loop.env_steps,
               "map_updates": loop.map_updates, "elites": len(loop.archive),
               "coverage": stats.coverage, "qd_score": stats.qd_score,
               "median_elite": stats.obj_p50, "reevaluation": fresh,
               "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
               "curve": curve}
        results[name] = row
        results_path.write_text(json.dumps(results, indent=1))
        print(f"{name}: {wall / 60:.1f} min, {loop.env_steps / 1e6:.2f} M steps, "
              f"{loop.map_updates} updates, {len(loop.archive)} elites, "
              f"coverage {100 * stats.coverage:.2f} %, QD {stats.qd_score:.1f}, "
              f"median elite {stats.obj_p50:.2f} m, stored best {stats.obj_max:.2f} m, "
              f"re-evaluated best median "
              f"{fresh['best_median']:.2f} m, mean {fresh['mean_of_medians']:.2f} m",
              flush=True)


if __name__ == "__main__":
    main()
