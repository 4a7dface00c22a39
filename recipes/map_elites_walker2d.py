"""MAP-Elites on the Walker2D, the paper's map-creation baseline (Sec. III-D-1 / IV-E-1).

    python recipes/map_elites_walker2d.py                     # demo preset (default)
    python recipes/map_elites_walker2d.py --preset smoke      # seconds
    python recipes/map_elites_walker2d.py --preset paper --out runs/me_paper
    python recipes/map_elites_walker2d.py --env-steps 6500000 --map-updates 1000000000
    python recipes/map_elites_walker2d.py --out runs/x --resume

Writes to --out: config.json, metrics.csv (MMPRL's columns, one row per batch), map/ and
checkpoints/ (for --resume). With --env-steps the run also stops at that many environment
steps (for a comparison with an MMPRL run at equal simulation budget).
"""

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def parse_args(argv=None):
    from mmprl_rl.baselines.map_elites import MAP_ELITES_PRESETS

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="demo", choices=sorted(MAP_ELITES_PRESETS),
                        help="smoke: seconds; demo (default); paper: 321,000 map updates")
    parser.add_argument("--out", type=Path, default=None,
                        help="output directory (default: runs/map_elites_walker2d_<preset>)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--map-updates", type=int, default=None,
                        help="override the preset's map-update budget")
    parser.add_argument("--env-steps", type=int, default=None,
                        help="also stop after this many environment steps")
    parser.add_argument("--random-init", type=int, default=None,
                        help="override the number of uniformly sampled policies")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its last checkpoint (budgets "
                             "given here replace the saved ones)")
    parser.add_argument("--no-progress", action="store_true")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    import torch

    from mmprl_rl.baselines.map_elites import MapElites, map_elites_preset

    args = parse_args(argv)
    torch.set_num_threads(1)
    out = args.out or Path("runs") / f"map_elites_walker2d_{args.preset}"
    overrides = {}
    if args.map_updates is not None:
        overrides["total_map_updates"] = args.map_updates
    if args.env_steps is not None:
        overrides["total_env_steps"] = args.env_steps
    if args.resume:
        run = MapElites.resume(out, **overrides)
    else:
        if (out / "checkpoints" / "latest.json").exists():
            raise SystemExit(f"{out} already holds a run: pass --resume to continue it, or "
                             f"choose another --out (nothing was overwritten)")
        if args.random_init is not None:
            overrides["random_init_policies"] = args.random_init
        config = map_elites_preset(args.preset, seed=args.seed, **overrides)
        run = MapElites(config, out_dir=out)
    archive = run.run(progress=not args.no_progress)
    s = archive.stats
    print(json.dumps({"algorithm": "map_elites", "preset": args.preset, "out": str(out),
                      "policies": run.policies, "map_updates": run.map_updates,
                      "env_steps": run.env_steps, "wall_time_s": round(run.wall_time, 1),
                      "num_elites": s.num_elites, "coverage": s.coverage,
                      "qd_score": s.qd_score, "best_m": s.obj_max, "mean_m": s.obj_mean,
                      "std_m": s.obj_std}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
