"""Standalone DDPG baseline policies (paper Sec. IV-E-2): 8 seeds, best policy kept.

    python recipes/ddpg_baselines.py --domain walker2d                  # demo preset
    python recipes/ddpg_baselines.py --domain hexapod --preset smoke    # seconds
    python recipes/ddpg_baselines.py --domain walker2d --preset paper   # 30,000 episodes

The same loop and agents as MMPRL's, with the standalone DDPG emitter: no agent ever
restarts from the map. Writes to --out what every run writes (config.json, metrics.csv,
map/, logs/, checkpoints/ for --resume) and policies/ (meta.json and one actor per seed:
the one with the highest evaluation return, not the last), which
``recipes/adapt_eval.py --baselines`` reads. ``--help`` lists the training options
(``--set``, ``--config``, ``--backend``).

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


def parse_evaluate_args(argv):
    parser = argparse.ArgumentParser(description="Evaluate saved baseline policies in "
                                                 "scenarios (the paper's crosses).")
    parser.add_argument("--evaluate", type=Path, required=True, metavar="DIR",
                        help="the run (or policies/) directory to evaluate")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--scenario", nargs="+", default=None)
    group.add_argument("--all-scenarios", action="store_true",
                       help="the domain's default scenario list")
    parser.add_argument("--episodes-per-scenario", type=int, default=5,
                        help="episodes per policy and scenario")
    parser.add_argument("--seed", type=int, default=0, help="task seed of the first episode")
    parser.add_argument("--map", type=Path, default=None,
                        help="also run this map's best elite (the paper's initial policy, "
                             "the stars) on the same initial states")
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
        from mmprl_rl.networks import actor_from_params

        path = args.map / "map" if (args.map / "map").is_dir() else args.map
        archive = GridArchive.load(path, expected_domain=domain)
        best = archive.best()
        policies = policies + [("map_best", actor_from_params(archive.network_config,
                                                              best.snapshot["actor"]))]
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
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--evaluate" in argv:
        import torch

        torch.set_num_threads(1)
        return evaluate(parse_evaluate_args(argv))
    from mmprl_rl.cli import main as train

    return train("ddpg", argv)


if __name__ == "__main__":
    sys.exit(main())
