"""Standalone DDPG baseline policies (paper Sec. IV-E-2): 8 seeds, best policy kept.

    python recipes/ddpg_baselines.py --domain walker2d                  # demo preset
    python recipes/ddpg_baselines.py --domain hexapod --preset smoke    # seconds
    python recipes/ddpg_baselines.py --domain walker2d --preset paper   # 30,000 episodes

Writes to --out: config.json, evaluations.csv (every noise-free evaluation of every seed)
and policies/ (meta.json and one actor per seed: the one with the highest evaluation
return, not the last), which ``recipes/adapt_eval.py --baselines`` reads.

    # the crosses of the paper's Figs. 5 / 8: each saved policy's distance per scenario
    python recipes/ddpg_baselines.py --evaluate runs/ddpg_walker2d_demo --all-scenarios

With --evaluate nothing is trained: the policies of DIR run --episodes noise-free episodes
in each scenario (the same initial states for every policy) and DIR/crosses.json gets
{scenario: {policy: mean distance}}.
"""

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--domain", default="walker2d", choices=["walker2d", "hexapod"])
    parser.add_argument("--preset", default="demo", choices=["smoke", "demo", "paper"],
                        help="smoke: seconds; demo (default); paper: 30,000 (Walker2D) / "
                             "20,000 (hexapod) episodes per seed")
    parser.add_argument("--out", type=Path, default=None,
                        help="output directory (default: runs/ddpg_<domain>_<preset>)")
    parser.add_argument("--seed", type=int, default=0, help="seeds are seed .. seed + 7")
    parser.add_argument("--seeds", type=int, default=None, help="number of seeds (default 8)")
    parser.add_argument("--episodes", type=int, default=None,
                        help="override the episode budget per seed")
    parser.add_argument("--frames", type=int, default=None,
                        help="override the environment-step budget per seed")
    parser.add_argument("--eval-every", type=int, default=None,
                        help="update blocks between noise-free evaluations")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--evaluate", type=Path, default=None, metavar="DIR",
                        help="evaluate the saved policies of DIR instead of training")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--scenario", nargs="+", default=None, help="with --evaluate")
    group.add_argument("--all-scenarios", action="store_true",
                       help="with --evaluate: the domain's default scenario list")
    parser.add_argument("--episodes-per-scenario", type=int, default=5,
                        help="with --evaluate: episodes per policy and scenario")
    parser.add_argument("--map", type=Path, default=None,
                        help="with --evaluate: also run this map's best elite (the paper's "
                             "initial policy, the stars) on the same initial states")
    return parser.parse_args(argv)


def evaluate(args) -> int:
    """The saved policies' mean distance in each scenario (the paper's crosses)."""
    from mmprl_rl.baselines.ddpg import (
        evaluate_baseline_policies,
        load_baseline_policies,
        read_baseline_meta,
    )
    from mmprl_rl.envs import load_domain

    meta = read_baseline_meta(args.evaluate)
    domain = meta["domain"]
    module = load_domain(domain)
    scenarios = (list(module.SCENARIOS.default_set) if args.all_scenarios
                 else args.scenario or ["N"])
    for name in scenarios:  # fail on a bad name before any work
        module.SCENARIOS.parse(name)
    policies = load_baseline_policies(args.evaluate)
    extra = {}
    if args.map is not None:
        from mmprl_rl.archive import GridArchive

        path = args.map / "map" if (args.map / "map").is_dir() else args.map
        archive = GridArchive.load(path, expected_domain=domain)
        best = archive.best()
        policies = policies + [("map_best", archive.policy(best.cell))]
        extra = {"map": str(path), "map_best_cell": list(best.cell),
                 "map_best_stored": best.performance}
    results = {name: evaluate_baseline_policies(policies, domain, name,
                                                episodes=args.episodes_per_scenario,
                                                seed=args.seed)
               for name in scenarios}
    crosses = {s: {k: v for k, v in r.items() if k != "map_best"} for s, r in results.items()}
    if extra:
        extra["initial"] = {s: r["map_best"] for s, r in results.items()}
    target = Path(meta["_dir"]).parent / "crosses.json"
    target.write_text(json.dumps({"domain": domain, "episodes": args.episodes_per_scenario,
                                  "seed": args.seed, "crosses": crosses, **extra}, indent=2))
    for name, values in crosses.items():
        star = f"   map best {extra['initial'][name]:6.2f}" if extra else ""
        print(f"{name:>6}: " + "  ".join(f"{v:6.2f}" for v in values.values()) + star)
    print(target)
    return 0


def main(argv=None) -> int:
    import torch

    from mmprl_rl.baselines.ddpg import DDPGBaselines, ddpg_baseline_preset

    args = parse_args(argv)
    torch.set_num_threads(1)
    if args.evaluate is not None:
        return evaluate(args)
    out = args.out or Path("runs") / f"ddpg_{args.domain}_{args.preset}"
    if (out / "policies" / "meta.json").exists():
        raise SystemExit(f"{out} already holds baseline policies; choose another --out "
                         f"(nothing was overwritten)")
    overrides = {"seed": args.seed}
    for name, value in (("num_seeds", args.seeds), ("episodes", args.episodes),
                        ("frames", args.frames), ("eval_every", args.eval_every)):
        if value is not None:
            overrides[name] = value
    config = ddpg_baseline_preset(args.domain, args.preset, **overrides)
    run = DDPGBaselines(config, out_dir=out)
    tracker = run.run(progress=not args.no_progress)
    print(json.dumps({
        "domain": args.domain, "preset": args.preset, "out": str(out),
        "policies": str(out / "policies"), "frames_per_seed": run.frames,
        "episodes_per_seed": run.ensemble.episodes.tolist(),
        "wall_time_s": round(run.wall_time, 1),
        "best_eval_return": [round(float(v), 2) for v in tracker.best_score],
        "last_eval_return": [round(float(v), 2) for v in tracker.last_score],
        "best_eval_distance_m": [round(float(i["eval_performance"]), 3)
                                 for i in tracker.info]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
