"""``mmprl-adapt-eval``: M-BOA over a map in damaged or changed scenarios (paper Sec. IV-B, V-B).

::

    mmprl-map --domain hexapod                        # first, a map (demo preset)
    mmprl-adapt-eval --all-scenarios                  # hexapod, the paper's scenario list
    mmprl-adapt-eval --domain walker2d --map runs/mmprl_walker2d_demo/map \\
        --scenario L3 H20 S-10 --runs 20
    mmprl-adapt-eval --all-scenarios --preset smoke --fig7

The command line of :mod:`mmprl_rl.adaptation.experiments` (``recipes/adapt_eval.py`` is
the same program). Writes to ``--out``: ``config.json`` (resolved options), ``runs.csv``
and ``runs.json`` (one row per run), ``summary.json`` (per scenario: medians and quartiles
of trials, post-adaptation distance, initial-policy distance, wall and simulated time),
``adaptation.png`` (boxplots of distance with the initial policy as a star, and of
trials) and, with ``--fig7``, ``trial_curves.png`` (best distance so far against trials
for several rho, paper Fig. 7). A bad argument ends it with one line before any work
(exit status 2); so does an expected library error (:mod:`mmprl_rl.errors`).
"""

from __future__ import annotations

import argparse
import csv
import io
from collections.abc import Sequence
from pathlib import Path

__all__ = ["FIG7_SCENARIOS", "PRESETS", "PRESET_ALIASES", "build_parser", "main", "parse_args"]

FIG7_SCENARIOS = {"hexapod": ["T25", "T3"], "walker2d": ["L3", "H20"]}
"""The scenarios of the ``--fig7`` curves, per domain."""


PER_TRIAL_FIELDS = ("best_so_far", "trial_cells", "trial_distances")  # lists: JSON only
SEED_LIMIT = 2**32  # run r's simulation seed, seed + r, seeds numpy's RandomState


PRESETS = {"smoke": "smoke", "demo": "default", "paper": "paper"}
"""The ``--preset`` names (those of the map recipes) -> their
:data:`~mmprl_rl.adaptation.experiments.ADAPT_EVAL_PRESETS` key."""

PRESET_ALIASES = {"default": "demo"}
"""Earlier ``--preset`` names still taken -> the name they stand for."""


def _preset(text: str) -> str:
    return PRESET_ALIASES.get(text, text)


def build_parser() -> argparse.ArgumentParser:
    """The arguments of ``mmprl-adapt-eval``."""
    from mmprl_rl.cli_flags import MAP_HELP, ListAction, add_domain_argument, add_plugin_argument

    parser = argparse.ArgumentParser(
        description="M-BOA adaptation of a map's robot in damaged or changed scenarios "
                    "(paper Sec. IV-B, V-B).")
    add_domain_argument(parser, default="hexapod")
    parser.add_argument("--map", type=Path, default=None,
                        help=f"{MAP_HELP} (default: runs/mmprl_<domain>_demo/map)")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--scenario", action=ListAction, default=None, metavar="NAME",
                       help="scenario names, space- or comma-separated (e.g. L3 H20 or "
                            "L3,H20; default: N)")
    group.add_argument("--all-scenarios", action="store_true",
                       help="the domain's default list (the paper's figure)")
    parser.add_argument("--preset", default="demo", type=_preset, choices=list(PRESETS),
                        help="runs per scenario and trial caps: smoke: 1 run, 3 trials, "
                             "seconds; demo (default; 'default' is an alias): 5 runs, 20 "
                             "trials; paper: 100 runs, 50 trials")
    parser.add_argument("--runs", type=int, default=None, help="runs per scenario (>= 1)")
    parser.add_argument("--rho", type=float, default=None,
                        help="the Matern kernel's length scale on descriptors scaled to "
                             "[0, 1] (default: the M-BOA preset's)")
    parser.add_argument("--kappa", type=float, default=None,
                        help="UCB's exploration weight (default: the M-BOA preset's)")
    parser.add_argument("--alpha", type=float, default=None,
                        help="stop once the best trial reaches this fraction of the highest "
                             "predicted distance (default: the M-BOA preset's)")
    parser.add_argument("--max-trials", type=int, default=None, help="M-BOA's trial cap")
    parser.add_argument("--mboa-preset", default="paper", choices=["paper", "ite"],
                        help="M-BOA's options (default: paper)")
    parser.add_argument("--baselines", type=Path, default=None,
                        help="standalone DDPG policies (recipes/ddpg_baselines.py output): "
                             "their distances per scenario are drawn as crosses")
    parser.add_argument("--fig7", action="store_true",
                        help="also run the rho in {0.2, 0.3, 0.4} curves (paper Fig. 7)")
    add_plugin_argument(parser, examples="a domain (then --domain NAME) or new scenario "
                                         "names")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the damaged simulations (run r uses seed + r)")
    parser.add_argument("--out", type=Path, default=None,
                        help="output directory (default: runs/adapt_<domain>_<preset>); an "
                             "earlier output there is replaced, anything else refused")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Parses and checks the arguments; a bad one ends the program with one line naming the
    flag, the value and what is allowed (exit status 2), before anything is built."""
    from mmprl_rl.adaptation import MBOAConfig
    from mmprl_rl.adaptation.experiments import ADAPT_EVAL_PRESETS

    parser = build_parser()
    args = parser.parse_args(argv)
    preset = ADAPT_EVAL_PRESETS[PRESETS[args.preset]]
    for flag, value in (("--runs", args.runs), ("--max-trials", args.max_trials)):
        if value is not None and value < 1:
            parser.error(f"{flag} {value}: must be an integer >= 1")
    runs = preset.runs if args.runs is None else args.runs
    if not 0 <= args.seed <= SEED_LIMIT - runs:
        parser.error(f"--seed {args.seed}: must be in [0, {SEED_LIMIT - runs}] (run r "
                     f"seeds its simulation with seed + r, below 2**32)")
    for key in ("rho", "kappa", "alpha", "max_trials"):
        value = getattr(args, key)
        if value is not None:
            try:
                MBOAConfig.from_preset(args.mboa_preset, **{key: value})
            except (TypeError, ValueError) as err:
                parser.error(f"--{key.replace('_', '-')} {value}: {err}")
    if args.map is not None and not args.map.exists():
        parser.error(f"--map {str(args.map)!r}: no such file or directory")
    if args.baselines is not None and not args.baselines.exists():
        parser.error(f"--baselines {str(args.baselines)!r}: no such file or directory")
    args.parser = parser
    return args


def _check_names(args: argparse.Namespace) -> list[str]:
    """Checks what plugins may add to: the domain, the scenario names (after --plugin)."""
    from domains.common import load_domain
    from mmprl_rl.cli_flags import check_domain, import_plugins
    from mmprl_rl.errors import check_scenarios

    parser = args.parser
    import_plugins(parser, args.plugin)
    check_domain(parser, args.domain)
    if args.fig7 and args.domain not in FIG7_SCENARIOS:
        parser.error(f"--fig7: drawn for the domains {sorted(FIG7_SCENARIOS)}, not "
                     f"{args.domain!r}")
    domain = load_domain(args.domain)
    scenarios = (list(domain.SCENARIOS.default_set) if args.all_scenarios
                 else args.scenario or ["N"])
    check_scenarios(parser, args.domain, scenarios)
    return scenarios


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the adaptation experiments with command-line arguments ``argv``; returns 0.

    An expected library error (a damaged or foreign map or baseline directory, a bad name)
    ends it with one line and exit status 2; anything else keeps its traceback.
    """
    from mmprl_rl.mujoco_gl import prepare_mujoco_gl

    prepare_mujoco_gl()  # headless; a bad value is not fatal (nothing renders); before MuJoCo
    from mmprl_rl.errors import library_errors_as_one_line, run_errors_as_one_line

    args = parse_args(argv)
    # a full or read-only disk: one line (exit status 1); the scenarios done are kept
    with run_errors_as_one_line(args.out or Path("runs")), \
            library_errors_as_one_line(args.parser):
        return _run(args, _check_names(args))


def _run(args: argparse.Namespace, scenarios: list[str]) -> int:
    import torch
    from tqdm.auto import tqdm

    from mmprl_rl.adaptation.experiments import (
        ADAPT_EVAL_PRESETS,
        adapt_in_scenario,
        summarise,
    )
    from mmprl_rl.archive import GridArchive
    from mmprl_rl.checkpoint import atomic_write_file
    from mmprl_rl.viz.plotting import plot_adaptation, plot_trial_curves

    torch.set_num_threads(1)
    preset = ADAPT_EVAL_PRESETS[PRESETS[args.preset]]
    from mmprl_rl.map_files import map_path as saved_map

    map_path = (saved_map(args.map) if args.map
                else Path("runs") / f"mmprl_{args.domain}_demo" / "map")
    if not map_path.exists():
        args.parser.exit(2, f"{args.parser.prog}: error: no map at {map_path}: build one "
                            f"first with `mmprl-map --domain {args.domain}` or pass "
                            f"--map PATH\n")
    archive = GridArchive.load(map_path, expected_domain=args.domain)
    if len(archive) == 0:
        args.parser.exit(2, f"{args.parser.prog}: error: the map at {map_path} is empty: "
                            f"nothing to adapt with\n")
    policies = None
    if args.baselines is not None:
        from mmprl_rl.emitters.ddpg_policies import load_baseline_policies

        policies = load_baseline_policies(args.baselines, expected_domain=args.domain)
    runs = preset.runs if args.runs is None else args.runs
    options = {"config": args.mboa_preset,
               "max_trials": preset.max_trials if args.max_trials is None
               else args.max_trials}
    for key in ("rho", "kappa", "alpha"):
        if getattr(args, key) is not None:
            options[key] = getattr(args, key)
    out = args.out or Path("runs") / f"adapt_{args.domain}_{args.preset}"
    foreign = _not_adaptation_output(out)
    if foreign:
        args.parser.exit(2, f"{args.parser.prog}: error: --out {out} holds files that are "
                            f"not this command's output ({', '.join(foreign[:3])}"
                            f"{', ...' if len(foreign) > 3 else ''}): choose an empty or new "
                            f"directory (nothing was changed)\n")
    out.mkdir(parents=True, exist_ok=True)
    config = {"domain": args.domain, "map": str(map_path), "scenarios": scenarios,
              "runs": runs, "preset": args.preset, "mboa": options,
              "max_steps": preset.max_steps, "seed": args.seed, "plugins": args.plugin,
              "map_elites": len(archive),
              "map_best": archive.stats.obj_max}
    _write_json(config, out / "config.json")

    records = {}
    bar = tqdm(total=runs * len(scenarios), desc="adaptation runs", disable=args.no_progress)
    for name in scenarios:
        bar.set_postfix(scenario=name)
        records[name] = adapt_in_scenario(archive, name, runs=runs, seed=args.seed,
                                          mboa_options=options,
                                          max_steps=preset.max_steps, progress=bar)
        rows = [r.to_dict() for recs in records.values() for r in recs]
        _write_json(rows, out / "runs.json")  # after every scenario, whole or not at all
    bar.close()

    text = io.StringIO(newline="")
    # the per-trial lists live in runs.json only
    fields = [k for k in rows[0] if k not in PER_TRIAL_FIELDS]
    writer = csv.DictWriter(text, fieldnames=fields, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_file(out / "runs.csv", lambda handle: handle.write(text.getvalue().encode()))
    summary = {name: summarise(recs) for name, recs in records.items()}
    crosses = None
    if policies is not None:
        from mmprl_rl.emitters.ddpg_policies import evaluate_baseline_policies

        crosses = {}
        for name in scenarios:
            per_policy = evaluate_baseline_policies(policies, args.domain, name, episodes=runs,
                                                    seed=args.seed,
                                                    max_steps=preset.max_steps)
            crosses[name] = list(per_policy.values())
            summary[name]["ddpg_baselines"] = per_policy
    _write_json(summary, out / "summary.json")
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
        _write_json({n: {str(k): v for k, v in c.items()} for n, c in curves.items()},
                    out / "trial_curves.json")

    for name, s in summary.items():
        print(f"{name:>6}: trials {s['trials']['median']:.0f}  post-adaptation "
              f"{s['post_adaptation']['median']:.2f} m  initial {s['initial']['median']:.2f} m")
    print(f"results in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


OUTPUT_FILES = frozenset({"config.json", "runs.json", "runs.csv", "summary.json",
                          "adaptation.png", "trial_curves.png", "trial_curves.json"})
"""What this command writes to ``--out``: an earlier output there is replaced."""


def _not_adaptation_output(out: Path) -> list[str]:
    """The entries of ``out`` this command does not write (``out`` itself when it is a
    file): a map run's directory or a user's files, which it must not overwrite."""
    from mmprl_rl.checkpoint import unknown_entries

    return unknown_entries(out, OUTPUT_FILES)


def _write_json(obj: object, path: Path) -> None:
    """``obj`` as JSON in ``path``, whole or not at all, in its own key order."""
    from mmprl_rl.checkpoint import atomic_write_json

    atomic_write_json(obj, path, sort_keys=False, indent=1)
