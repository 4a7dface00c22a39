"""M-BOA adaptation of a map's robot in damaged / changed scenarios (paper Sec. IV-B, V-B).

    python recipes/mmprl_hexapod.py                  # first, a map (demo preset)
    python recipes/adapt_eval.py --all-scenarios     # hexapod, the paper's scenario list
    python recipes/adapt_eval.py --domain walker2d --map runs/mmprl_walker2d_demo/map \\
        --scenario L3 H20 S-10 --runs 20
    python recipes/adapt_eval.py --all-scenarios --preset smoke --fig7

Writes to --out: config.json (resolved options), runs.csv and runs.json (one row per run),
summary.json (per scenario: medians and quartiles of trials, post-adaptation distance,
initial-policy distance, wall and simulated time), adaptation.png (boxplots of distance
with the initial policy as a star, and of trials) and, with --fig7, trial_curves.png
(best distance so far vs trials for several rho, paper Fig. 7).
"""

import argparse
import csv
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; set before MuJoCo loads
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

FIG7_SCENARIOS = {"hexapod": ["T25", "T3"], "walker2d": ["L3", "H20"]}


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--domain", default="hexapod", help="hexapod (default) or walker2d")
    parser.add_argument("--map", type=Path, default=None,
                        help="map directory (default: runs/mmprl_<domain>_demo/map)")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--scenario", nargs="+", default=None, help="scenario names")
    group.add_argument("--all-scenarios", action="store_true",
                       help="the domain's default list (the paper's figure)")
    parser.add_argument("--preset", default="default", choices=["smoke", "default", "paper"],
                        help="runs per scenario and trial caps (AdaptEvalConfig)")
    parser.add_argument("--runs", type=int, default=None, help="runs per scenario")
    parser.add_argument("--rho", type=float, default=None)
    parser.add_argument("--kappa", type=float, default=None)
    parser.add_argument("--alpha", type=float, default=None)
    parser.add_argument("--max-trials", type=int, default=None)
    parser.add_argument("--mboa-preset", default="paper", help="paper (default) or ite")
    parser.add_argument("--baselines", type=Path, default=None,
                        help="standalone DDPG policies (recipes/ddpg_baselines.py output): "
                             "their distances per scenario are drawn as crosses")
    parser.add_argument("--fig7", action="store_true",
                        help="also run the rho in {0.2, 0.3, 0.4} curves (paper Fig. 7)")
    parser.add_argument("--plugin", action="append", default=[], metavar="MODULE_OR_PATH",
                        help="import a module (or .py file) first, e.g. one that registers "
                             "new scenario names; repeatable")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--no-progress", action="store_true")
    return parser.parse_args(argv)


def main(argv=None):
    import torch
    from tqdm.auto import tqdm

    from mmprl_rl.adaptation.experiments import (
        ADAPT_EVAL_PRESETS,
        adapt_in_scenario,
        summarise,
    )
    from mmprl_rl.archive import GridArchive
    from mmprl_rl.envs import load_domain
    from mmprl_rl.plotting import plot_adaptation, plot_trial_curves
    from mmprl_rl.plugins import import_plugin

    args = parse_args(argv)
    for plugin in args.plugin:
        import_plugin(plugin)
    torch.set_num_threads(1)
    preset = ADAPT_EVAL_PRESETS[args.preset]
    domain = load_domain(args.domain)
    map_path = args.map or Path("runs") / f"mmprl_{args.domain}_demo" / "map"
    if not map_path.exists():
        raise SystemExit(f"no map at {map_path}: build one first with "
                         f"`python recipes/mmprl_{args.domain}.py` or pass --map PATH")
    archive = GridArchive.load(map_path, expected_domain=args.domain)
    scenarios = (list(domain.SCENARIOS.default_set) if args.all_scenarios
                 else args.scenario or ["N"])
    for name in scenarios:  # fail on a bad name before any work
        domain.SCENARIOS.parse(name)
    runs = args.runs or preset.runs
    options = {"config": args.mboa_preset,
               "max_trials": args.max_trials or preset.max_trials}
    for key in ("rho", "kappa", "alpha"):
        if getattr(args, key) is not None:
            options[key] = getattr(args, key)
    out = args.out or Path("runs") / f"adapt_{args.domain}_{args.preset}"
    out.mkdir(parents=True, exist_ok=True)
    config = {"domain": args.domain, "map": str(map_path), "scenarios": scenarios,
              "runs": runs, "preset": args.preset, "mboa": options,
              "max_steps": preset.max_steps, "seed": args.seed, "plugins": args.plugin,
              "map_elites": len(archive),
              "map_best": archive.stats.obj_max}
    (out / "config.json").write_text(json.dumps(config, indent=2))

    records = {}
    bar = tqdm(total=runs * len(scenarios), desc="adaptation runs", disable=args.no_progress)
    for name in scenarios:
        bar.set_postfix(scenario=name)
        records[name] = adapt_in_scenario(archive, name, runs=runs, seed=args.seed,
                                          mboa_options=options,
                                          max_steps=preset.max_steps, progress=bar)
    bar.close()

    rows = [r.to_dict() for recs in records.values() for r in recs]
    (out / "runs.json").write_text(json.dumps(rows, indent=1))
    with open(out / "runs.csv", "w", newline="") as handle:
        fields = [k for k in rows[0] if k != "best_so_far"]
        writer = csv.DictWriter(handle, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    summary = {name: summarise(recs) for name, recs in records.items()}
    crosses = None
    if args.baselines is not None:
        from mmprl_rl.baselines.ddpg import evaluate_baseline_policies, load_baseline_policies

        policies = load_baseline_policies(args.baselines, expected_domain=args.domain)
        crosses = {}
        for name in scenarios:
            per_policy = evaluate_baseline_policies(policies, args.domain, name, episodes=runs,
                                                    seed=args.seed,
                                                    max_steps=preset.max_steps)
            crosses[name] = list(per_policy.values())
            summary[name]["ddpg_baselines"] = per_policy
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    plot_adaptation({n: [r.post_adaptation for r in recs] for n, recs in records.items()},
                    {n: [r.trials for r in recs] for n, recs in records.items()},
                    out / "adaptation.png",
                    initial={n: summary[n]["initial"]["median"] for n in records},
                    baselines=crosses,
                    title=f"M-BOA on the {args.domain} map ({len(archive)} elites)")

    if args.fig7:
        curves = {}
        for name in FIG7_SCENARIOS[args.domain]:
            curves[name] = {}
            for rho in (0.2, 0.3, 0.4):
                fixed = {**options, "rho": rho, "alpha": None,
                         "max_trials": preset.fig7_trials}
                recs = adapt_in_scenario(archive, name, runs=runs, seed=args.seed,
                                         mboa_options=fixed, max_steps=preset.max_steps)
                curves[name][rho] = [r.best_so_far for r in recs]
        plot_trial_curves(curves, out / "trial_curves.png")
        (out / "trial_curves.json").write_text(json.dumps(
            {n: {str(k): v for k, v in c.items()} for n, c in curves.items()}))

    for name, s in summary.items():
        print(f"{name:>6}: trials {s['trials']['median']:.0f}  post-adaptation "
              f"{s['post_adaptation']['median']:.2f} m  initial {s['initial']['median']:.2f} m")
    print(f"results in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
