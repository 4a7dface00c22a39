"""Baselines (paper Sec. IV-E): MAP-Elites, standalone DDPG, comparison, renders, heatmaps."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from mmprl_rl.archive import GridArchive
from mmprl_rl.config import ConfigError
from mmprl_rl.emitters import GaussianConfig
from mmprl_rl.emitters.ddpg_policies import (
    BestPolicyTracker,
    evaluate_baseline_policies,
    load_baseline_policies,
    read_baseline_meta,
)
from mmprl_rl.networks import actor_from_params
from mmprl_rl.presets import preset
from mmprl_rl.qd import METRIC_FIELDS, LoopConfig, QDLoop, RunConfig
from mmprl_rl.viz.compare import compare_at_budgets, format_comparison, row_at
from mmprl_rl.viz.map_plots import nested_grid, nested_position, plot_map_heatmap
from tests.recipes import load_recipe
from tests.small_runs import agents_only

ROOT = Path(__file__).resolve().parents[1]
WALKER_PARAMS = 3306  # the paper (Sec. V-A): "The policies contain 3306 parameters"


_recipe = load_recipe


def _small(*, total_map_updates=40, total_env_steps=None, task_kwargs=None,
           **changes) -> RunConfig:
    emitter = GaussianConfig(random_init_policies=3, policies_per_batch=2,
                             episodes_per_policy=10, max_steps=30)
    return RunConfig("walker2d", emitter.replace(**changes), task_kwargs=task_kwargs or {},
                     loop=LoopConfig(total_map_updates=total_map_updates,
                                     total_env_steps=total_env_steps, checkpoint_every=0,
                                     log_every=1))


def _map_elites(out_dir=None, **changes) -> QDLoop:
    return QDLoop(_small(**changes), out_dir=out_dir or "unused", tensorboard=False)


def _flat_params(params: TensorDict, keys) -> torch.Tensor:
    return torch.cat([params.get(k).reshape(params.batch_size[0], -1) for k in keys], dim=1)


def _run_batch(me: QDLoop, n: int | None = None):
    """One round through the emitter's three steps, told to the loop."""
    proposal = me.emitter.propose(me.archive, n)
    result = me.emitter.evaluate(proposal)
    added = me.tell(me.emitter.make_candidates(proposal, result))
    return proposal, result, added


# -- MAP-Elites -------------------------------------------------------------------------------

def test_paper_settings_of_the_presets():
    paper = preset("map_elites", "walker2d", "paper")
    em = paper.emitter
    assert (em.random_init_policies, em.init_low, em.init_high, em.mutation_std,
            em.episodes_per_policy, paper.loop.total_map_updates) == (4000, -5.0, 5.0, 0.1, 10,
                                                                      321_000)
    with pytest.raises(ConfigError, match="unknown map_elites preset for walker2d 'nope'"):
        preset("map_elites", "walker2d", "nope")
    with pytest.raises(ValueError, match="mutation_std"):
        GaussianConfig(mutation_std=0.0)


def test_random_phase_samples_every_parameter_uniformly_in_range():
    me = _map_elites(policies_per_batch=4)
    proposal = me.emitter.propose(me.archive)
    assert not proposal.from_map.any()
    keys = me.emitter._keys
    flat = _flat_params(proposal.params, keys)
    assert flat.shape == (4, WALKER_PARAMS)
    assert flat.min() >= -5.0 and flat.max() <= 5.0
    assert flat.min() < -4.99 and flat.max() > 4.99  # the whole range is used
    # U(-5, 5): mean 0, std 10 / sqrt(12) = 2.887 (13,224 draws: s.e. 0.025 and 0.018)
    assert abs(float(flat.mean())) < 0.1
    assert abs(float(flat.std()) - 10 / 12**0.5) < 0.06
    # policies differ from each other; buffers (action scale/bias) are untouched
    assert not torch.equal(flat[0], flat[1])
    module = proposal.params["module"]
    assert torch.all(module["action_scale"] == 1.0) and torch.all(module["action_bias"] == 0.0)


def test_switches_to_mutation_after_the_stated_number_of_policies():
    me = _map_elites(random_init_policies=3)
    origins = []
    for _ in range(3):
        proposal, _, _ = _run_batch(me)
        origins.append((proposal.index.tolist(), proposal.from_map.tolist()))
    # policies 1..3 uniform, from policy 4 on a mutated elite
    assert origins == [([1, 2], [False, False]), ([3, 4], [False, True]),
                       ([5, 6], [True, True])]


def test_mutation_perturbs_every_parameter_of_an_elite_with_std_0_1():
    me = _map_elites(random_init_policies=1, policies_per_batch=4)
    _run_batch(me, 1)
    proposal = me.emitter.propose(me.archive)
    assert proposal.from_map.all()
    keys = me.emitter._keys
    children = _flat_params(proposal.params, keys)
    diffs = []
    for i, cell in enumerate(proposal.parent_cells):
        parent = me.archive.snapshot(tuple(int(c) for c in cell))["actor"]
        parent_flat = _flat_params(parent.unsqueeze(0), keys)[0]
        diffs.append(children[i] - parent_flat)
        # buffers are copied, not perturbed
        assert torch.equal(proposal.params[i]["module", "action_scale"],
                           parent["module", "action_scale"])
    diff = torch.stack(diffs)
    assert torch.all(diff != 0)  # every parameter is perturbed
    # N(0, 0.1^2) on 4 x 3306 parameters: s.e. of the std about 0.0006
    assert abs(float(diff.std()) - 0.1) < 0.004
    assert abs(float(diff.mean())) < 0.005


def test_each_policy_runs_ten_episodes_and_each_episode_updates_the_map():
    me = _map_elites(policies_per_batch=2)
    proposal, result, added = _run_batch(me)
    # 2 policies x 10 episodes = 20 map updates; env steps are the episodes' steps
    assert me.archive.map_updates == me.map_updates == 20
    assert me.env_steps == int(result.steps.sum()) and result.steps.shape == (20,)
    for p in range(2):
        rows = slice(10 * p, 10 * p + 10)
        # the same policy, ten different initial states: ten different episodes
        assert np.unique(np.round(result.performance[rows], 9)).size == 10
    # map updated per episode: each touched cell holds the best episode that reached it,
    # with that episode's policy and provenance
    cells = added.cell
    for cell in np.unique(cells):
        members = np.flatnonzero(cells == cell)
        best = members[np.argmax(result.performance[members])]
        elite = me.archive[int(cell)]
        assert elite.performance == pytest.approx(result.performance[best])
        assert elite.iteration == proposal.index[best // 10]
        stored = _flat_params(elite.snapshot["actor"].unsqueeze(0), me.emitter._keys)
        policy = _flat_params(proposal.params[best // 10].unsqueeze(0), me.emitter._keys)
        assert torch.equal(stored, policy)
    # every elite carries the same untrained critic (the archive's format needs one)
    critic = me.archive[int(cells[0])].snapshot["critic"]
    assert torch.equal(critic.flatten_keys(".")["module.obs_branch.weight"],
                       me.emitter._critic_params.flatten_keys(".")["module.obs_branch.weight"])


def test_the_ten_episodes_of_a_policy_are_that_policy_s():
    # Without initial-state noise the ten episodes of one policy are the same episode, and
    # two policies give different ones: the rows of a policy really ran its parameters.
    me = _map_elites(task_kwargs={"reset_noise_scale": 0.0})
    _, result, _ = _run_batch(me)
    for p in range(2):
        rows = slice(10 * p, 10 * p + 10)
        assert np.all(result.performance[rows] == result.performance[10 * p])
        assert np.all(result.raw_descriptor[rows] == result.raw_descriptor[10 * p])
    assert result.performance[0] != result.performance[10]


def test_run_stops_at_the_env_step_budget_and_logs_mmprl_columns(tmp_path):
    probe = _map_elites(tmp_path / "probe", total_map_updates=20)  # one batch of 20
    probe.run(progress=False)
    budget = probe.env_steps + 1  # passed by the second batch, whatever the seed's
    me = _map_elites(tmp_path, total_map_updates=10**9, total_env_steps=budget)
    me.run(progress=False)
    with open(tmp_path / "metrics.csv", newline="") as handle:
        reader = csv.DictReader(handle)
        rows = list(reader)
        assert tuple(reader.fieldnames) == METRIC_FIELDS
    steps = [int(r["env_steps"]) for r in rows]
    assert steps[-1] >= budget > steps[-2]  # stopped at the first batch past the budget
    assert len(rows) == 2
    assert [int(r["map_updates"]) for r in rows] == [20 * (i + 1) for i in range(len(rows))]
    loaded = GridArchive.load(tmp_path / "map", expected_domain="walker2d")
    assert loaded.map_updates == me.map_updates and len(loaded) == len(me.archive)


def test_resume_is_bit_identical_to_an_uninterrupted_run(tmp_path):
    whole = _map_elites(tmp_path / "whole", total_map_updates=60)
    whole.run(progress=False)
    first = _map_elites(tmp_path / "split", total_map_updates=20)
    first.run(progress=False)
    resumed = QDLoop.resume(tmp_path / "split", total_map_updates=60, tensorboard=False)
    resumed.run(progress=False)
    a, b = whole.archive.as_columns(), resumed.archive.as_columns()
    for key in ("cell", "performance", "raw_descriptor", "iteration", "map_update"):
        np.testing.assert_array_equal(a[key], b[key])
    assert whole.env_steps == resumed.env_steps

    def rows(path):
        with open(path / "metrics.csv", newline="") as handle:
            return [{k: v for k, v in r.items() if k != "wall_time"}
                    for r in csv.DictReader(handle)]
    assert rows(tmp_path / "whole") == rows(tmp_path / "split")


# -- DDPG baselines ---------------------------------------------------------------------------

def test_tracker_keeps_the_best_policy_not_the_last():
    tracker = BestPolicyTracker(2)
    history = [[1.0, 5.0], [3.0, 2.0], [2.0, 5.0]]  # agent 0 peaks in the middle; agent 1 ties
    for step, scores in enumerate(history):
        params = TensorDict({"w": torch.full((2, 3), float(step))}, batch_size=[2])
        tracker.update(scores, params, step=[step, step])
        params["w"].add_(100.0)  # training on must not change what was kept
    assert tracker.best_score.tolist() == [3.0, 5.0]
    assert tracker.last_score.tolist() == [2.0, 5.0]
    assert [info["step"] for info in tracker.info] == [1, 0]  # best, and earliest of a tie
    assert torch.all(tracker.params[0]["w"] == 1.0) and torch.all(tracker.params[1]["w"] == 0.0)
    with pytest.raises(ValueError, match="finite"):
        tracker.update([np.nan, 1.0], TensorDict({"w": torch.zeros(2, 3)}, batch_size=[2]))


class _Recorder:
    """Wraps an emitter's ``ask`` to keep every round's candidates."""

    def __init__(self, emitter):
        self.rounds = []
        self._ask = emitter.ask
        emitter.ask = self

    def __call__(self, archive, **kwargs):
        candidates = self._ask(archive, **kwargs)
        self.rounds.append((candidates.episode_return.copy(),
                            candidates.snapshots["actor"].clone()))
        return candidates


@pytest.fixture(scope="module")
def ddpg_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("ddpg")
    run = QDLoop(preset("ddpg", "walker2d", "smoke"), out_dir=out, tensorboard=False)
    recorder = _Recorder(run.emitter)
    run.run(progress=False)
    return run, out, recorder.rounds


def test_ddpg_smoke_keeps_each_seeds_highest_evaluation(ddpg_run):
    run, out, rounds = ddpg_run
    assert len(rounds) == run.round == 4  # 8 map updates of 2 agents
    meta = read_baseline_meta(out)
    assert meta["domain"] == "walker2d" and len(meta["policies"]) == 2
    policies = load_baseline_policies(out, expected_domain="walker2d")
    assert [name for name, _ in policies] == ["ddpg_seed0", "ddpg_seed1"]
    for agent, (entry, (_, actor)) in enumerate(zip(meta["policies"], policies, strict=True)):
        returns = [float(r[agent]) for r, _ in rounds]
        best = int(np.argmax(returns))  # the first of equal maxima
        assert entry["eval_return"] == pytest.approx(returns[best])
        assert entry["iteration"] == best + 1
        assert entry["last_eval_return"] == pytest.approx(returns[-1])
        # the kept actor is the one evaluated at its best iteration, not the last one
        kept = rounds[best][1][agent]
        loaded = TensorDict.from_module(actor)
        for key in kept.keys(True, True):
            assert torch.equal(loaded[key], kept[key])
        action = actor(TensorDict({"observation": torch.randn(17)}, batch_size=[]))["action"]
        assert action.shape == (6,) and bool(torch.all(action.abs() <= 1.0))


def test_standalone_ddpg_never_reads_the_map_and_resumes_exactly(tmp_path):
    config = preset("ddpg", "walker2d", "smoke")
    whole = QDLoop(config, out_dir=tmp_path / "whole", tensorboard=False)
    whole.archive.sample = None  # any parent selection from the map would fail
    whole.run(progress=False)
    part = QDLoop(config.replace(loop=config.loop.replace(total_map_updates=4)),
                  out_dir=tmp_path / "part", tensorboard=False)
    part.run(progress=False)
    resumed = QDLoop.resume(tmp_path / "part", total_map_updates=8, tensorboard=False)
    resumed.run(progress=False)
    a, b = (load_baseline_policies(p / "policies") for p in (tmp_path / "whole",
                                                             tmp_path / "part"))
    for (_, x), (_, y) in zip(a, b, strict=True):
        assert (TensorDict.from_module(x) == TensorDict.from_module(y)).all()
    assert read_baseline_meta(tmp_path / "whole")["policies"] == \
        read_baseline_meta(tmp_path / "part")["policies"]


def test_baseline_crosses_are_each_policys_mean_distance_in_the_scenario(ddpg_run):
    from mmprl_rl.viz.render import record_rollout

    _, out, _ = ddpg_run
    policies = load_baseline_policies(out)
    crosses = evaluate_baseline_policies(policies, "walker2d", "L3", episodes=2, seed=5,
                                         max_steps=150)
    assert list(crosses) == ["ddpg_seed0", "ddpg_seed1"]
    for name, actor in policies:  # lockstep = one at a time, up to float32 rounding
        alone = [record_rollout(actor, "walker2d", scenario="L3", seed=5 + j,
                                max_steps=150).performance for j in range(2)]
        assert crosses[name] == pytest.approx(np.mean(alone), abs=1e-6)


def test_ddpg_recipe_evaluate_writes_the_crosses(ddpg_run, capsys):
    _, out, _ = ddpg_run
    main = _recipe("ddpg_baselines").main
    assert main(["--evaluate", str(out), "--scenario", "N", "L3",
                 "--episodes-per-scenario", "1"]) == 0
    crosses = json.loads((out / "crosses.json").read_text())["crosses"]
    assert list(crosses) == ["N", "L3"] and list(crosses["L3"]) == ["ddpg_seed0",
                                                                    "ddpg_seed1"]
    assert crosses["L3"] == pytest.approx(evaluate_baseline_policies(
        load_baseline_policies(out), "walker2d", "L3", episodes=1, seed=0))
    with pytest.raises(SystemExit, match="2"):  # one line naming the scenario, exit 2
        main(["--evaluate", str(out), "--scenario", "X9"])


def test_load_baseline_policies_errors(ddpg_run, tmp_path):
    _, out, _ = ddpg_run
    with pytest.raises(FileNotFoundError, match="no baseline policies"):
        load_baseline_policies(tmp_path / "missing")
    with pytest.raises(ValueError, match="for domain 'walker2d', expected 'hexapod'"):
        load_baseline_policies(out, expected_domain="hexapod")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "meta.json").write_text(json.dumps({"format": "something else"}))
    with pytest.raises(ValueError, match="not a baseline-policy directory"):
        load_baseline_policies(bad)


def test_ddpg_recipe_smoke_hexapod(tmp_path, capsys):
    main = _recipe("ddpg_baselines").main
    assert main(["--domain", "hexapod", "--preset", "smoke", "--out", str(tmp_path),
                 "--no-progress"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert len(summary["best_eval_return"]) == 2
    assert all(b >= last for b, last in zip(summary["best_eval_return"],
                                            summary["last_eval_return"], strict=True))
    (name, actor), _ = load_baseline_policies(tmp_path, expected_domain="hexapod")
    action = actor(TensorDict({"observation": torch.zeros(41)}, batch_size=[]))["action"]
    assert action.shape == (18,)


# -- comparison, figures, renders -------------------------------------------------------------

def _metrics(map_updates, env_steps, coverage):
    n = len(map_updates)
    cols = {k: np.zeros(n) for k in METRIC_FIELDS}
    cols.update(map_updates=np.array(map_updates, float), env_steps=np.array(env_steps, float),
                coverage=np.array(coverage, float), num_elites=np.array(coverage) * 15625)
    return cols


def test_compare_at_budgets_reads_each_run_at_mmprls_final_budgets():
    mmprl = _metrics([8, 16], [8000, 16500], [0.001, 0.002])
    me = _metrics([80, 160, 240, 320], [2000, 9000, 16400, 17000], [0.01, 0.02, 0.03, 0.04])
    by_updates, by_steps = compare_at_budgets(mmprl, me)
    assert by_updates.budget == "map_updates" and by_updates.value == 16
    assert by_updates.note == "first logged row beyond the budget"
    assert by_updates.map_elites["map_updates"] == 80
    assert by_steps.value == 16500 and by_steps.reached and by_steps.note == ""
    assert by_steps.map_elites["env_steps"] == 16400  # last row at or below the budget
    assert by_steps.ahead()["coverage"] is False
    with pytest.raises(ValueError, match="no logged row"):
        row_at(me, x="env_steps", budget=10)
    short = _metrics([80], [2000], [0.01])
    assert compare_at_budgets(mmprl, short)[1].note == "budget not reached"
    assert "equal env steps (16,500)" in format_comparison([by_steps])


@pytest.fixture(scope="module")
def logged_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    mm = QDLoop(agents_only("walker2d"), out_dir=root / "mmprl", tensorboard=False)
    mm.run(progress=False)
    config = preset("map_elites", "walker2d", "smoke")
    config = config.replace(loop=config.loop.replace(total_env_steps=mm.env_steps,
                                                     total_map_updates=10**9))
    QDLoop(config, out_dir=root / "map_elites", tensorboard=False).run(progress=False)
    return root


def test_compare_recipe_draws_fig3_from_logged_runs(logged_runs, tmp_path):
    main = _recipe("compare_map_creation").main
    out = tmp_path / "cmp"
    assert main(["--mmprl", str(logged_runs / "mmprl"), "--map-elites",
                 str(logged_runs / "map_elites" / "metrics.csv"), "--out", str(out),
                 "--reevaluate", "1"]) == 0
    for name in ("fig3_map_updates.png", "fig3_env_steps.png", "heatmap_mmprl.png",
                 "heatmap_map_elites.png"):
        assert (out / name).stat().st_size > 1000, name
    assert "| equal env steps" in (out / "comparison.md").read_text()
    again = json.loads((out / "reevaluation.json").read_text())
    for label, run in (("MMPRL", "mmprl"), ("MAP-Elites", "map_elites")):
        best = GridArchive.load(logged_runs / run / "map").best()
        assert again[label]["cells"] == [list(best.cell)]  # the K = 1 best elite
        assert again[label]["map_performance"] == [pytest.approx(best.performance)]
    comparison = json.loads((out / "comparison.json").read_text())
    assert [c["budget"] for c in comparison] == ["map_updates", "env_steps"]
    assert comparison[1]["map_elites"]["env_steps"] <= comparison[1]["value"]


def test_nested_grid_places_each_cell_at_its_nested_position():
    rng = np.random.default_rng(0)
    values = rng.normal(size=(5, 5, 5, 5, 5, 5))
    image = nested_grid(values)
    assert image.shape == (125, 125)
    for cell in [(0, 0, 0, 0, 0, 0), (4, 3, 2, 1, 0, 4), (1, 2, 3, 4, 0, 1)]:
        row, col = nested_position(cell, values.shape)
        # outer entries (0 across, 1 up) step by 25 cells, the innermost by 1
        assert col == 25 * cell[0] + 5 * cell[2] + cell[4]
        assert row == 25 * cell[1] + 5 * cell[3] + cell[5]
        assert image[row, col] == values[cell]
    other = nested_grid(values, x_dims=(5, 4, 3), y_dims=(2, 1, 0))
    assert other[nested_position((1, 2, 3, 4, 0, 1), values.shape, x_dims=(5, 4, 3),
                                 y_dims=(2, 1, 0))] == values[1, 2, 3, 4, 0, 1]
    with pytest.raises(ValueError, match="must split"):
        nested_grid(values, x_dims=(0, 1), y_dims=(1, 2, 3, 4, 5))


def test_heatmap_and_time_lapse_files(logged_runs, tmp_path):
    from PIL import Image

    from mmprl_rl.viz.render import record_rollout, render_frames, save_gif, save_strip

    archive = GridArchive.load(logged_runs / "map_elites" / "map")
    assert plot_map_heatmap(archive, tmp_path / "heat.png").stat().st_size > 1000
    actor = actor_from_params(archive.network_config, archive.best().snapshot["actor"])
    rollout = record_rollout(actor, "walker2d", seed=3, max_steps=12)
    assert rollout.states.shape[0] == rollout.steps + 1
    assert rollout.performance == pytest.approx(rollout.x_positions[-1]
                                                - rollout.x_positions[0])
    first, last = render_frames(rollout, [0, rollout.steps], width=64, height=48)
    assert first.shape == (48, 64, 3) and first.dtype == np.uint8
    assert np.abs(first.astype(int) - last.astype(int)).sum() > 0  # the robot moved
    save_strip(rollout, tmp_path / "strip.png", num_frames=3, first=0, width=64, height=48)
    assert Image.open(tmp_path / "strip.png").size[0] > 64 * 3
    save_gif(rollout, tmp_path / "walk.gif", every=4, width=64, height=48)
    gif = Image.open(tmp_path / "walk.gif")
    assert gif.n_frames == len(range(0, rollout.steps + 1, 4))
    with pytest.raises(ValueError, match="outside the recorded episode"):
        render_frames(rollout, [rollout.steps + 1])


def test_render_recipe_best_elite(logged_runs, tmp_path, capsys):
    main = _recipe("render_policy").main
    out = tmp_path / "best.png"
    overlay = tmp_path / "overlay.png"
    assert main(["--map", str(logged_runs / "mmprl"), "--best", "--steps", "20", "--frames",
                 "2", "--first", "0", "--width", "64", "--height", "48", "--out", str(out),
                 "--overlay", str(overlay)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["steps"] <= 20 and out.stat().st_size > 1000
    assert overlay.stat().st_size > 1000
    with pytest.raises(SystemExit):
        main(["--map", str(logged_runs / "mmprl"), "--cell", "9,9", "--out", str(out)])
