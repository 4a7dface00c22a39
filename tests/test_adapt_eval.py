"""Adaptation experiments: M-BOA over a saved map in damaged scenarios, end to end (paper
Sec. V-B): mmprl_rl.adaptation.experiments and recipes/adapt_eval.py."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from domains.common import load_domain
from mmprl_rl.adaptation.experiments import adapt_in_scenario, mboa_for_archive
from mmprl_rl.archive import GridArchive
from mmprl_rl.networks import build_actor, build_critic, domain_network

ROOT = Path(__file__).resolve().parents[1]


def small_map(domain_name: str, n: int = 12, seed: int = 0) -> GridArchive:
    """A map of n random actor-critic pairs in distinct cells (performances made up)."""
    domain = load_domain(domain_name)
    cfg = domain_network(domain_name)
    archive = GridArchive(domain.DESCRIPTOR_SPACE, network_config=cfg, domain=domain_name)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    space = domain.DESCRIPTOR_SPACE
    cells = rng.choice(np.prod(space.grid_shape), size=n, replace=False)
    raw = space.value(np.stack(np.unravel_index(cells, space.grid_shape), axis=1))
    snaps = torch.stack([TensorDict({"actor": TensorDict.from_module(build_actor(cfg)),
                                     "critic": TensorDict.from_module(build_critic(cfg))})
                         for _ in range(n)])
    archive.add(snaps, rng.uniform(0, 5, size=n), raw)
    return archive


def test_first_trial_is_the_maps_best_and_records_are_consistent():
    archive = small_map("walker2d")
    records = adapt_in_scenario(archive, "L3", runs=2, seed=3,
                                mboa_options={"max_trials": 4}, max_steps=40)
    best_cell = archive.stats.best_cell
    assert mboa_for_archive(archive).suggest().id == best_cell
    for rec in records:
        assert 1 <= rec.trials <= 4
        assert rec.post_adaptation == max(rec.best_so_far) >= rec.initial
        assert rec.best_so_far[0] == rec.initial
        # the trials in order: the map's best first, each distance the one M-BOA was told
        assert len(rec.trial_cells) == len(rec.trial_distances) == rec.trials
        assert rec.trial_cells[0] == best_cell and rec.trial_distances[0] == rec.initial
        assert rec.best_cell in rec.trial_cells
        assert list(np.maximum.accumulate(rec.trial_distances)) == rec.best_so_far
        assert all(c in archive for c in rec.trial_cells)
        assert rec.to_dict()["trial_cells"][0] == list(best_cell)
        assert 0 < rec.sim_time_s <= rec.trials * 40 * 0.008 + 1e-9
    # two runs, two initial-state noises: the initial policy's distances differ
    assert records[0].initial != records[1].initial


def test_bad_runs_and_empty_map_are_rejected():
    archive = small_map("walker2d", n=2)
    with pytest.raises(ValueError, match="runs must be >= 1, got 0"):
        adapt_in_scenario(archive, "N", runs=0)
    empty = GridArchive(load_domain("walker2d").DESCRIPTOR_SPACE,
                        network_config=domain_network("walker2d"), domain="walker2d")
    with pytest.raises(ValueError, match="map is empty"):
        adapt_in_scenario(empty, "N", runs=1)


@pytest.mark.slow
@pytest.mark.parametrize("domain", ["walker2d", "hexapod"])
def test_all_scenarios_smoke_recipe(tmp_path, domain):
    small_map(domain, n=6).save(tmp_path / "map")
    out = tmp_path / "out"
    cmd = [sys.executable, str(ROOT / "recipes" / "adapt_eval.py"), "--domain", domain,
           "--map", str(tmp_path / "map"), "--all-scenarios", "--preset", "smoke",
           "--out", str(out), "--no-progress"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert list(summary) == list(load_domain(domain).SCENARIOS.default_set)
    assert (out / "adaptation.png").stat().st_size > 10_000
    rows = json.loads((out / "runs.json").read_text())
    assert len(rows) == len(summary)
    assert all(1 <= r["trials"] <= 3 for r in rows)


def test_recipe_rejects_a_bad_scenario_before_any_work(tmp_path):
    small_map("walker2d", n=2).save(tmp_path / "map")
    proc = subprocess.run([sys.executable, str(ROOT / "recipes" / "adapt_eval.py"),
                           "--domain", "walker2d", "--map", str(tmp_path / "map"),
                           "--scenario", "N", "Q7", "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0 and "Q7" in proc.stderr and "Valid forms" in proc.stderr
    assert not (tmp_path / "o" / "runs.json").exists()


def test_recipe_draws_ddpg_baseline_crosses(tmp_path):
    from mmprl_rl.emitters.ddpg_policies import BestPolicyTracker, save_baseline_policies

    cfg = domain_network("walker2d")
    small_map("walker2d", n=3).save(tmp_path / "map")
    torch.manual_seed(1)
    params = torch.stack([TensorDict.from_module(build_actor(cfg)).detach().clone()
                          for _ in range(2)])
    tracker = BestPolicyTracker(2)
    tracker.update(np.array([1.0, 2.0]), params, frames=np.array([0, 0]))
    save_baseline_policies(tmp_path / "ddpg", tracker, domain="walker2d", network_config=cfg,
                           seeds=[0, 1])
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, str(ROOT / "recipes" / "adapt_eval.py"),
                           "--domain", "walker2d", "--map", str(tmp_path / "map"),
                           "--scenario", "N", "L3", "--preset", "smoke", "--baselines",
                           str(tmp_path / "ddpg"), "--out", str(out), "--no-progress"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    for name in ("N", "L3"):
        crosses = summary[name]["ddpg_baselines"]
        assert len(crosses) == 2 and all(np.isfinite(v) for v in crosses.values())
    assert summary["N"]["ddpg_baselines"] != summary["L3"]["ddpg_baselines"]
