"""Fresh episodes: the archive's remeasure, which elites a finished map re-measures, the
recipe, and lockstep runs of several jobs (the side emitters' shared evaluator)."""

import csv
import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from domains.common import load_domain
from mmprl_rl.archive import AddStatus, GridArchive
from mmprl_rl.networks import build_actor, build_critic, run_network
from mmprl_rl.qd import QDLoop
from mmprl_rl.sim.evaluation import EvaluationResult
from mmprl_rl.sim.reevaluation import REMEASURE_SEED, pending_top_elites, remeasure_top
from tests.recipes import load_recipe
from tests.small_runs import agents_only
from tests.test_archive import (
    SPACE2,
    assert_same_archive,
    centre,
    make_archive,
    random_snapshots,
)


def _archive_of(performances: dict[tuple[int, int], float]) -> GridArchive:
    archive = make_archive()
    for k, (cell, perf) in enumerate(performances.items()):
        archive.add_single(random_snapshots(1, k)[0], perf, centre(SPACE2, cell))
    return archive


def test_remeasure_replaces_the_stored_performance_and_keeps_the_elite(tmp_path):
    archive = _archive_of({(0, 0): 20.0, (1, 1): 5.0, (2, 2): 1.0})
    before = archive.elite((0, 0))
    assert archive.stats.obj_max == 20.0  # cached before the re-measure
    archive.remeasure([[0, 0], [2, 2]], [3.0, 1.5], episodes=3)
    after = archive.elite((0, 0))
    assert after.performance == 3.0 and after.remeasured_episodes == 3
    assert archive.elite((1, 1)).remeasured_episodes == 0
    assert archive.elite((2, 2)).performance == 1.5
    np.testing.assert_array_equal(after.raw_descriptor, before.raw_descriptor)
    assert (after.agent_id, after.map_update) == (before.agent_id, before.map_update)
    for key in before.snapshot.keys(True, True):
        assert torch.equal(after.snapshot.get(key), before.snapshot.get(key))
    assert len(archive) == 3 and archive.map_updates == 3  # a re-measure is no map update
    assert archive.stats.obj_max == 5.0  # the cached statistics follow
    # a later candidate must beat the re-measured performance, not the lucky one
    result = archive.add_single(random_snapshots(1, 9)[0], 4.0, centre(SPACE2, (0, 0)))
    assert result.status == AddStatus.IMPROVE_EXISTING
    assert archive.elite((0, 0)).remeasured_episodes == 0  # a new elite, as offered
    # the field is saved and loaded
    archive.remeasure([[1, 1]], [4.5], episodes=5)
    archive.save(tmp_path / "map")
    loaded = GridArchive.load(tmp_path / "map")
    assert_same_archive(archive, loaded)
    assert loaded.elite((1, 1)).remeasured_episodes == 5
    assert archive.actors_only().elite((1, 1)).remeasured_episodes == 5


def test_bad_remeasures_name_the_value_and_change_nothing():
    archive = _archive_of({(0, 0): 2.0, (1, 1): 1.0})
    before = archive.as_columns()
    cases = [
        (([[3, 3]], [1.0]), {"episodes": 3}, r"cannot remeasure empty cells \[\[3, 3\]\]"),
        (([[0, 0], [0, 0]], [1.0, 2.0]), {"episodes": 3}, "cells must be distinct"),
        (([[0, 0]], [np.nan]), {"episodes": 3}, "performance must be 1 finite values"),
        (([[0, 0]], [1.0, 2.0]), {"episodes": 3}, "performance must be 1 finite values"),
        (([[0, 0, 0]], [1.0]), {"episodes": 3}, r"cells must have shape \(m, 2\)"),
        (([[0, 4]], [1.0]), {"episodes": 3}, r"cells outside the grid \(4, 4\)"),
        (([[0, 0]], [1.0]), {"episodes": 0}, "episodes must be an integer >= 1, got 0"),
    ]
    for args, kwargs, message in cases:
        with pytest.raises(ValueError, match=message):
            archive.remeasure(*args, **kwargs)
    for key, value in archive.as_columns().items():
        np.testing.assert_array_equal(value, before[key], err_msg=key)


def test_pending_top_elites_are_the_best_never_remeasured_best_first():
    archive = _archive_of({(0, 0): 1.0, (0, 1): 9.0, (0, 2): 7.0, (0, 3): 8.0,
                           (1, 0): 7.0, (1, 1): 3.0})
    cells = pending_top_elites(archive, top=4, limit=10)
    # the 4 best are 9, 8 and the two 7s (the earlier inserted first)
    assert cells.tolist() == [[0, 1], [0, 3], [0, 2], [1, 0]]
    assert pending_top_elites(archive, top=4, limit=2).tolist() == [[0, 1], [0, 3]]
    archive.remeasure([[0, 1]], [8.5], episodes=3)
    # still among the 4 best, but measured: the next ones are pending
    assert pending_top_elites(archive, top=4, limit=10).tolist() == [[0, 3], [0, 2], [1, 0]]
    archive.remeasure([[0, 3]], [0.5], episodes=3)  # a lucky one sinks out of the top 4
    assert pending_top_elites(archive, top=4, limit=10).tolist() == [[0, 2], [1, 0], [1, 1]]
    assert pending_top_elites(make_archive(), top=4, limit=2).shape == (0, 2)


def _walker_archive(performances: list[float]) -> tuple[GridArchive, list[float]]:
    """A Walker2D map with one elite per performance; each actor's first weight is its
    tag (its index), to tell which elites were run."""
    config = agents_only("walker2d")
    network = run_network(config)
    space = load_domain("walker2d").DESCRIPTOR_SPACE
    archive = GridArchive(space, network_config=network, domain="walker2d")
    for k, perf in enumerate(performances):
        actor = TensorDict.from_module(build_actor(network)).detach().clone()
        actor["module", "body", "0", "weight"][0, 0] = float(k)
        critic = TensorDict.from_module(build_critic(network)).detach().clone()
        cell = np.array([k % 5, k // 5 % 5, 0, 0, 0, 0])
        archive.add_single(TensorDict({"actor": actor, "critic": critic}, []), perf,
                           space.value(cell))
    return archive, performances


def test_remeasure_top_measures_until_the_whole_top_is_measured(monkeypatch):
    archive, _ = _walker_archive([1.0, 20.0, 3.0, 15.0, 2.0])
    # every fresh episode of elite k walks k m (its tag)

    seeds = []

    def fake_evaluate(template, params, envs, domain, **kwargs):
        seeds.extend(env.task.random.get_state()[1][0] for env in envs)
        tags = params["module", "body", "0", "weight"][:, 0, 0].numpy().astype(float)
        n = len(tags)
        return EvaluationResult(performance=tags, raw_descriptor=np.zeros((n, 6)),
                                episode_return=np.zeros(n), steps=np.ones(n, np.int64),
                                terminated=np.zeros(n, dtype=bool))

    monkeypatch.setattr("mmprl_rl.sim.evaluation.evaluate_actors", fake_evaluate)
    cells, stored, after = remeasure_top(archive, top=2, batch=1, episodes=3)
    # the 20 m elite (tag 1) sinks to 1 m, which lets the 3 m one (tag 2) into the top 2;
    # the 15 m one (tag 3) stays there at 3 m; tag 2 then measures 2 m, level with the
    # unmeasured 2 m of tag 4, and the earlier inserted (tag 2) keeps the place: done
    assert [c[0] for c in cells.tolist()] == [1, 3, 2]
    assert stored.tolist() == [20.0, 15.0, 3.0] and after.tolist() == [1.0, 3.0, 2.0]
    assert pending_top_elites(archive, top=2, limit=9).shape == (0, 6)
    assert archive.best(with_snapshot=False).performance == 3.0
    # episode j of every elite on task seed REMEASURE_SEED + j
    expected = [np.random.RandomState(REMEASURE_SEED + j).get_state()[1][0] for j in range(3)]
    assert seeds == expected * 3
    with pytest.raises(ValueError, match="remeasure_top: batch must be >= 1, got 0"):
        remeasure_top(archive, batch=0)


def test_remeasure_map_recipe_writes_a_corrected_copy_and_refuses_bad_input(tmp_path,
                                                                             capsys):
    base = agents_only("walker2d")
    run = tmp_path / "run"
    QDLoop(base, out_dir=run, tensorboard=False).run(progress=False)
    recipe = load_recipe("remeasure_map")
    before = GridArchive.load(run / "map")
    assert recipe.main(["--map", str(run), "--top", "2", "--episodes", "1",
                        "--no-reevaluate", "--out", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    lines, _, rest = out.partition("\n{")
    summary = json.loads("{" + rest)
    assert summary["remeasured"] == len(lines.splitlines()) >= min(2, len(before))
    assert summary["reevaluated_before"] is None and summary["elites"] == len(before)
    corrected = GridArchive.load(tmp_path / "out" / "map")
    columns = corrected.as_columns()
    top = np.argsort(-columns["performance"], kind="stable")[:2]
    assert np.all(columns["remeasured_episodes"][top] == 1)
    assert_same_archive(GridArchive.load(run / "map"), before)  # the input is unchanged
    empty = GridArchive(before.descriptor_space, network_config=before.network_config,
                        domain=before.domain)
    empty.save(tmp_path / "empty")
    for argv, message in (
            (["--top", "0"], "--top must be >= 1, got 0"),
            ([], f"--out {str(tmp_path / 'out')!r} exists"),
            (["--map", str(tmp_path / "empty"), "--out", str(tmp_path / "o2")],
             "is empty: nothing to re-measure"),
    ):
        with pytest.raises(SystemExit) as info:
            recipe.main(["--map", str(run), "--out", str(tmp_path / "out"), *argv])
        assert info.value.code == 2
        assert message in capsys.readouterr().err


def test_jobs_in_one_lockstep_run_equal_the_jobs_run_alone():
    from mmprl_rl.sim.envs import BatchedDomainEnv
    from mmprl_rl.sim.evaluation import MedianJob, evaluate_median_jobs

    network = run_network(agents_only("walker2d"))
    torch.manual_seed(3)
    actors = torch.stack([TensorDict.from_module(build_actor(network)).detach().clone()
                          for _ in range(5)])
    domain, template = load_domain("walker2d"), build_actor(network)

    def jobs():  # 3 actors of 1 episode and 2 of 3, in simulations seeded alike each time
        envs = BatchedDomainEnv("walker2d", 9, seed=11).envs
        return [MedianJob(actors[:3], envs[:3], 1), MedianJob(actors[3:], envs[3:], 3)]

    together = evaluate_median_jobs(template, jobs(), domain)
    alone = [evaluate_median_jobs(template, [job], domain)[0] for job in jobs()]
    for (median, every), (median_alone, every_alone) in zip(together, alone, strict=True):
        for name in ("performance", "raw_descriptor", "episode_return", "steps"):
            np.testing.assert_array_equal(getattr(median, name), getattr(median_alone, name))
            np.testing.assert_array_equal(getattr(every, name), getattr(every_alone, name))
    assert [len(every.performance) for _, every in together] == [3, 6]
    with pytest.raises(ValueError, match="need 3 envs per actor: 2 actors, 5 envs"):
        evaluate_median_jobs(template, [MedianJob(actors[3:], jobs()[1].envs[:5], 3)],
                             domain)


def count_evaluations(monkeypatch) -> list[int]:
    """From now on, the number of simulations of each lockstep run (``evaluate_actors``
    call), appended to the returned list; the runs themselves are real."""
    from mmprl_rl.qd import group
    from mmprl_rl.sim import evaluation

    calls: list[int] = []
    real = evaluation.evaluate_actors

    def counting(template, params, envs, domain, **kwargs):
        calls.append(len(envs))
        return real(template, params, envs, domain, **kwargs)

    monkeypatch.setattr(evaluation, "evaluate_actors", counting)
    monkeypatch.setattr(group, "evaluate_actors", counting)  # the offspring's evaluator
    return calls


def test_the_offspring_of_two_side_emitters_share_one_lockstep_run_a_round(monkeypatch,
                                                                             tmp_path):
    from mmprl_rl.emitters import IsoLineConfig

    base = agents_only("walker2d")
    config = base.replace(side_emitters={"iso_line": IsoLineConfig(offspring=3),
                                         "more": IsoLineConfig(offspring=2)},
                          loop=base.loop.replace(total_map_updates=12, checkpoint_every=0))
    run = QDLoop(config, out_dir=tmp_path, tensorboard=False)
    run.step()  # an empty map: the agents alone
    calls = count_evaluations(monkeypatch)
    run.step()
    # the agents evaluate their candidates in their own lockstep run (2 simulations);
    # the 3 + 2 children run together in one
    assert sorted(calls) == [2, 5]
    with open(tmp_path / "candidates.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["round"] == "2"]
    assert [int(r["agent_id"]) for r in rows] == [0, 1, -1, -1, -1, -1, -1]
    run.emitter.close()
