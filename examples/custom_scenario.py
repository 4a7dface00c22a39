"""A scenario of your own: Walker2D on slippery feet, registered from outside the package.

Every domain parses scenario names with its ``SCENARIOS`` registry
(``domains/common/scenarios.py``): a name form is a regular expression and a builder that
returns a :class:`~domains.common.Scenario`, whose ``mjcf_edit`` hook edits the robot's
model tree, a ``dm_control.mjcf.RootElement`` in every domain (the hexapod's too), before
it is compiled. Registering a form makes the new names work everywhere a scenario name is
taken: ``make_env``, ``BatchedDomainEnv``, ``adapt_in_scenario`` and the recipes. This
script adds ``F<p>``: both feet with ``p`` percent of their friction (1.9). The hook is an
:class:`~domains.common.MjcfEdit` (a function and its arguments, equal by value), so the
domain builds the model text of each ``F<p>`` once and reuses it for every environment.

    python examples/custom_scenario.py --map runs/mmprl_walker2d_demo/map --scenario F10
    python examples/custom_scenario.py               # builds a small map first
    python examples/custom_scenario.py --smoke       # the test suite

One MuJoCo detail decides whether this scenario does anything: a contact's friction is
the *maximum* of its two geoms' frictions unless one geom has a higher ``priority``. The
floor has 0.7, so feet at 10% of 1.9 = 0.19 would still grip with 0.7; the edit therefore
also raises the feet's ``priority`` so that their own friction is the contact's.

How the adaptation runs in the new scenario: through the library,
``mmprl_rl.adaptation.experiments.adapt_in_scenario(archive, "F10", ...)``, and through the recipe
``recipes/adapt_eval.py``, whose ``main(argv)`` is called in this process after the
registration (a shell command ``python recipes/adapt_eval.py --scenario F10`` runs in a
fresh interpreter that has never imported this file, so it does not know ``F10``).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import re
import tempfile
from pathlib import Path

import numpy as np
import torch
from dm_control import mjcf
from tensordict import TensorDict

from domains.common import MjcfEdit, Scenario
from domains.walker2d import SCENARIOS
from mmprl_rl import (
    GridArchive,
    build_actor,
    build_critic,
    domain_network,
    evaluate_actors,
    load_domain,
)
from mmprl_rl.adaptation.experiments import adapt_in_scenario
from mmprl_rl.sim.envs import make_dm_env

FEET = ("foot_geom", "foot_left_geom")
USAGE = "F<p>, integer p in 1..1000 (both feet at p percent of their friction 1.9)"


# 1. The MJCF edit and the name form.
def scale_feet_friction(root: mjcf.RootElement, *, factor: float) -> None:
    """Multiplies the sliding friction of both feet; their friction rules their contacts."""
    for name in FEET:
        geom = root.find("geom", name)
        friction = np.array(geom.friction, dtype=np.float64)
        friction[0] *= factor
        geom.friction = friction
        geom.priority = 1  # above the floor's 0: the contact takes the foot's friction


def foot_friction(match: re.Match[str]) -> Scenario:
    percent = int(match.group(1))
    if not 1 <= percent <= 1000:
        raise ValueError(f"friction percent p must be in 1..1000, got {percent}")
    return Scenario(name=f"F{percent}", kind="foot_friction",
                    params={"percent": percent, "factor": percent / 100},
                    description=f"both feet at {percent}% of their friction",
                    mjcf_edit=MjcfEdit.of(scale_feet_friction, factor=percent / 100))


def register() -> None:
    """Adds the ``F<p>`` form to Walker2D's registry (once per process)."""
    if USAGE not in SCENARIOS.forms:
        SCENARIOS.register("foot_friction", r"F(\d+)", foot_friction, usage=USAGE)


register()  # at import, so that importing this file is enough to know F<p>


# 2. A small map to adapt with, when none is given: random actors, evaluated for real.
def build_small_map(path: Path, *, num_actors: int = 48, seed: int = 0) -> Path:
    """Random actors (weights scaled for variety) in the intact walker; the cells' winners."""
    domain = load_domain("walker2d")
    cfg = domain_network("walker2d")
    torch.manual_seed(seed)
    snapshots = []
    for _ in range(num_actors):
        actor, critic = build_actor(cfg), build_critic(cfg)
        with torch.no_grad():
            gain = float(torch.empty(1).uniform_(0.5, 4.0))
            for p in actor.parameters():
                p.mul_(gain)
        snapshots.append(TensorDict({"actor": TensorDict.from_module(actor),
                                     "critic": TensorDict.from_module(critic)}).detach())
    snapshots = torch.stack(snapshots)
    envs = [make_dm_env("walker2d", scenario="N", seed=seed + i) for i in range(num_actors)]
    result = evaluate_actors(build_actor(cfg), snapshots["actor"], envs, domain)
    archive = GridArchive(domain.DESCRIPTOR_SPACE, network_config=cfg, domain="walker2d",
                          config={"random_actors": num_actors, "seed": seed})
    archive.add(snapshots, result.performance, result.raw_descriptor)
    archive.save(path)
    return path


def load_recipe(name: str = "adapt_eval"):
    """Imports ``recipes/<name>.py`` (a script, not a package module) by path."""
    path = Path(__file__).resolve().parents[1] / "recipes" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"recipe_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main(*, map_path: str | Path | None = None, scenario: str = "F10", runs: int = 3,
         out: str | Path | None = None, smoke: bool = False, seed: int = 0) -> dict:
    torch.set_num_threads(1)
    scenario_obj = SCENARIOS.parse(scenario)  # UnknownScenarioError lists the valid forms
    print(f"{scenario_obj.name}: {scenario_obj.description}")
    out = Path(out or tempfile.mkdtemp(prefix="custom_scenario_"))
    if map_path is None:
        map_path = build_small_map(out / "map", num_actors=48, seed=seed)
    archive = GridArchive.load(map_path, expected_domain="walker2d")
    print(f"map {map_path}: {len(archive)} elites, best {archive.stats.obj_max:.2f} m")

    # 3. The library route: M-BOA adaptation runs in the new scenario.
    max_steps = 60 if smoke else None
    options = {"max_trials": 3 if smoke else 20}
    records = {name: adapt_in_scenario(archive, name, runs=1 if smoke else runs, seed=seed,
                                       mboa_options=options, max_steps=max_steps)
               for name in ("N", scenario_obj.name)}
    for name, recs in records.items():
        r = recs[0]
        print(f"{name:>5}: initial (map's best) {r.initial:6.2f} m, after {r.trials} trials "
              f"{r.post_adaptation:6.2f} m in cell {r.best_cell}")

    # 4. The recipe route: recipes/adapt_eval.py, in this process, where F<p> is known.
    recipe_out = out / "adapt_eval"
    argv = ["--domain", "walker2d", "--map", str(map_path), "--scenario", scenario_obj.name,
            "--out", str(recipe_out), "--no-progress", "--seed", str(seed)]
    argv += ["--preset", "smoke"] if smoke else ["--runs", str(runs)]
    load_recipe("adapt_eval").main(argv)
    summary = json.loads((recipe_out / "summary.json").read_text())
    return {"archive": archive, "scenario": scenario_obj, "records": records,
            "summary": summary, "recipe_out": recipe_out, "map_path": Path(map_path)}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--map", type=Path, default=None, help="a saved Walker2D map")
    parser.add_argument("--scenario", default="F10", help="an F<p> name (or any other)")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--smoke", action="store_true", help="the test suite's budget")
    ns = parser.parse_args()
    main(map_path=ns.map, scenario=ns.scenario, runs=ns.runs, out=ns.out, smoke=ns.smoke,
         seed=ns.seed)
