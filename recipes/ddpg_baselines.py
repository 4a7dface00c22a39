"""Standalone DDPG baseline policies (paper Sec. IV-E-2): 8 seeds, best policy kept.

    python recipes/ddpg_baselines.py --domain walker2d                  # demo preset
    python recipes/ddpg_baselines.py --domain hexapod --preset smoke    # seconds
    python recipes/ddpg_baselines.py --domain walker2d --preset paper   # 30,000 episodes
    python recipes/ddpg_baselines.py --plugin my_robot.py --domain my_robot  # your robot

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
import sys
from collections.abc import Sequence
from pathlib import Path

from mmprl_rl.mujoco_gl import prepare_mujoco_gl

prepare_mujoco_gl()  # before dm_control / mujoco are imported


SEED_LIMIT = 2**32  # episode j's simulation seed, seed + j, seeds numpy's RandomState


def build_evaluate_parser() -> argparse.ArgumentParser:
    """The ``--evaluate`` arguments (training takes :func:`mmprl_rl.cli.build_parser`'s)."""
    from mmprl_rl.cli_flags import MAP_HELP, ListAction, add_plugin_argument

    parser = argparse.ArgumentParser(description="Evaluate saved baseline policies in "
                                                 "scenarios (the paper's crosses).")
    parser.add_argument("--evaluate", type=Path, required=True, metavar="DIR",
                        help="the run (or policies/) directory to evaluate")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--scenario", action=ListAction, default=None, metavar="NAME",
                       help="scenario names, space- or comma-separated (default: N)")
    group.add_argument("--all-scenarios", action="store_true",
                       help="the domain's default scenario list")
    parser.add_argument("--episodes-per-scenario", type=int, default=5,
                        help="episodes per policy and scenario (>= 1)")
    parser.add_argument("--seed", type=int, default=0, help="task seed of the first episode")
    parser.add_argument("--map", type=Path, default=None,
                        help=f"also run this map's best elite (the paper's initial policy, "
                             f"the stars) on the same initial states: {MAP_HELP}")
    add_plugin_argument(parser, examples="the policies' domain or a scenario form")
    return parser


def parse_evaluate_args(argv: Sequence[str]) -> argparse.Namespace:
    """Parses and checks the ``--evaluate`` arguments; a bad one ends the recipe with one
    line naming the flag, the value and what is allowed (exit status 2)."""
    from mmprl_rl.cli_flags import import_plugins

    parser = build_evaluate_parser()
    args = parser.parse_args(argv)
    if args.episodes_per_scenario < 1:
        parser.error(f"--episodes-per-scenario {args.episodes_per_scenario}: must be an "
                     f"integer >= 1")
    top = SEED_LIMIT - args.episodes_per_scenario
    if not 0 <= args.seed <= top:
        parser.error(f"--seed {args.seed}: must be in [0, {top}] (episode j seeds its "
                     f"simulation with seed + j, below 2**32)")
    for flag, path in (("--evaluate", args.evaluate), ("--map", args.map)):
        if path is not None and not path.exists():
            parser.error(f"{flag} {str(path)!r}: no such file or directory")
    import_plugins(parser, args.plugin)
    args.parser = parser
    return args


def evaluate(args) -> int:
    """The saved policies' mean distance in each scenario (the paper's crosses).

    An expected library error (a damaged or foreign policy directory or map, a bad
    scenario name) ends it with one line and exit status 2; anything else keeps its
    traceback.
    """
    from mmprl_rl.errors import library_errors_as_one_line

    with library_errors_as_one_line(args.parser):
        return _evaluate(args)


def _evaluate(args) -> int:
    from domains.common import load_domain
    from mmprl_rl.emitters.ddpg_policies import (
        evaluate_baseline_policies,
        load_baseline_policies,
        read_baseline_meta,
    )
    from mmprl_rl.errors import check_scenarios

    meta = read_baseline_meta(args.evaluate)
    domain = meta["domain"]
    module = load_domain(domain)
    scenarios = (list(module.SCENARIOS.default_set) if args.all_scenarios
                 else args.scenario or ["N"])
    check_scenarios(args.parser, domain, scenarios)  # a bad name fails before any work
    policies = load_baseline_policies(args.evaluate)
    extra = {}
    if args.map is not None:
        from mmprl_rl.archive import GridArchive
        from mmprl_rl.map_files import map_path
        from mmprl_rl.networks import actor_from_params

        path = map_path(args.map)
        archive = GridArchive.load(path, expected_domain=domain)
        if len(archive) == 0:
            args.parser.error(f"--map {str(path)!r}: the map is empty")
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


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a == "--evaluate" or a.startswith("--evaluate=") for a in argv):
        import torch

        torch.set_num_threads(1)
        return evaluate(parse_evaluate_args(argv))
    from mmprl_rl.cli import main as train

    return train("ddpg", argv)


if __name__ == "__main__":
    sys.exit(main())
