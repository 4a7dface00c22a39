"""Re-measuring the top of the map: the archive's remeasure, which elites, the rounds,
determinism and resume."""

import csv
import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from mmprl_rl.archive import AddStatus, GridArchive
from mmprl_rl.cli import describe
from mmprl_rl.emitters import MMPRLConfig, RemeasureConfig, TopRemeasurement
from mmprl_rl.emitters.remeasure import pending_top_elites, remeasure_top
from mmprl_rl.envs import load_domain
from mmprl_rl.evaluation import EvaluationResult
from mmprl_rl.networks import build_actor, build_critic, run_network
from mmprl_rl.presets import preset
from mmprl_rl.qd import Candidates, Emitter, QDLoop, Remeasured
from tests.recipes import load_recipe
from tests.test_archive import (
    SPACE2,
    TINY,
    assert_same_archive,
    centre,
    make_archive,
    random_snapshots,
)
from tests.test_map_creation import _archives_equal, whole_twin_and_resumed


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
    config = preset("mmprl", "walker2d", "smoke")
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


def test_top_remeasurement_runs_the_pending_top_elites_for_fresh_episodes(monkeypatch):
    config = preset("mmprl", "walker2d", "smoke")
    archive, _ = _walker_archive([1.0, 20.0, 3.0, 15.0, 2.0])
    remeasure = TopRemeasurement(config, RemeasureConfig(top=3, per_round=2, episodes=3))
    assert len(remeasure.envs) == 6
    seen = {}

    def fake_evaluate(template, params, envs, domain, transitions=False):
        seen["tags"] = params["module", "body", "0", "weight"][:, 0, 0].tolist()
        seen["envs"] = len(envs)
        # the 20 m elite's fresh episodes walk 4, 1, 2 m; the 15 m one's 14, 16, 12 m
        return EvaluationResult(
            performance=np.array([4.0, 1.0, 2.0, 14.0, 16.0, 12.0]),
            raw_descriptor=np.zeros((6, 6)), episode_return=np.zeros(6),
            steps=np.array([100, 20, 50, 1000, 1000, 900]),
            terminated=np.zeros(6, dtype=bool))

    monkeypatch.setattr("mmprl_rl.evaluation.evaluate_actors", fake_evaluate)
    measured, stats, steps = remeasure.measure(archive)
    assert seen == {"tags": [1.0, 1.0, 1.0, 3.0, 3.0, 3.0], "envs": 6}
    assert measured.cells.tolist() == [[1, 0, 0, 0, 0, 0], [3, 0, 0, 0, 0, 0]]
    assert measured.performance.tolist() == [2.0, 14.0] and measured.episodes == 3
    assert stats["elites_remeasured"] == 2.0
    assert stats["remeasure_drop"] == pytest.approx(((20 - 2) + (15 - 14)) / 2)
    assert steps == 3070
    assert len(archive) == 5 and archive.elite((1, 0, 0, 0, 0, 0)).performance == 20.0
    archive.remeasure(measured.cells, measured.performance, episodes=measured.episodes)
    # the next round: the third of the top 3 (3.0 m), the measured two are done
    assert pending_top_elites(archive, top=3, limit=2).tolist() == [[2, 0, 0, 0, 0, 0]]


class _OneRound(Emitter):
    """Offers one candidate that beats the re-measured elite but not its stored luck."""

    network_config = TINY

    def __init__(self, cell) -> None:
        self.cell = cell

    def ask(self, archive, *, max_candidates):
        return Candidates(snapshots=random_snapshots(1, 5), performance=np.array([4.0]),
                          raw_descriptor=centre(SPACE2, self.cell)[None],
                          episode_return=np.zeros(1), env_steps=10,
                          agent_id=np.zeros(1, np.int64), iteration=np.ones(1, np.int64),
                          remeasured=Remeasured(cells=np.array([self.cell]),
                                                performance=np.array([3.0]), episodes=3))


def test_the_loop_stores_the_remeasures_before_it_offers_the_round(tmp_path, monkeypatch):
    config = preset("mmprl", "walker2d", "smoke")
    loop = QDLoop(config, out_dir=tmp_path, emitter=_OneRound((1, 1)), tensorboard=False)
    loop.archive = _archive_of({(1, 1): 20.0})
    loop.step()
    elite = loop.archive.elite((1, 1))
    assert elite.performance == 4.0 and elite.remeasured_episodes == 0
    with open(tmp_path / "remeasured.csv") as f:
        assert list(csv.DictReader(f)) == [{"round": "1", "map_updates": "0", "cell": "1 1",
                                            "stored": "20.0", "remeasured": "3.0",
                                            "episodes": "3"}]
    with pytest.raises(ValueError, match="only one part may remeasure"):
        Candidates.concatenate([loop.emitter.ask(None, max_candidates=1)] * 2)


def _remeasuring(config, **settings):
    return config.replace(emitter=config.emitter.replace(
        remeasure=RemeasureConfig(**settings)))


def test_same_seed_same_map_and_resume_with_remeasures_and_refusals(tmp_path):
    base = preset("mmprl", "walker2d", "smoke")
    config = _remeasuring(base, top=3, per_round=2, episodes=2)
    config = config.replace(loop=config.loop.replace(total_map_updates=16, checkpoint_every=2))
    whole, resumed = whole_twin_and_resumed(config, tmp_path, checkpoint_after=3, lost=2)
    resumed.run(progress=False)
    _archives_equal(whole.archive, resumed.archive)
    assert resumed.env_steps == whole.env_steps
    records = []
    for run in ("whole", "part"):  # the resumed run logs the lost rounds' rows once
        with open(tmp_path / run / "remeasured.csv") as f:
            records.append(list(csv.DictReader(f)))
    assert records[0] == records[1] and len(records[0]) >= 3
    columns = whole.archive.as_columns()
    top = np.argsort(-columns["performance"], kind="stable")[:3]
    assert np.all(columns["remeasured_episodes"][top] == 2)  # the top of the map measured
    plain = base.emitter.build(base)
    measuring = config.emitter.build(config)
    other = _remeasuring(base, top=3, per_round=1, episodes=2)
    other_emitter = other.emitter.build(other)
    try:
        with pytest.raises(ValueError, match="checkpoint re-measures its top elites, this "
                                             "run's remeasure.top is 0"):
            plain.load_state_dict(measuring.state_dict())
        with pytest.raises(ValueError, match="checkpoint does not re-measure its top elites"):
            measuring.load_state_dict(plain.state_dict())
        with pytest.raises(ValueError, match="re-measures its elites in 4 simulations, this "
                                             "run in 2 .*per_round 1, episodes 2"):
            other_emitter.load_state_dict(measuring.state_dict())
    finally:
        for emitter in (plain, measuring, other_emitter):
            emitter.close()


def test_remeasure_settings_are_checked_and_described():
    for name, value in (("top", -1), ("per_round", 0), ("episodes", 0), ("top", 2.5)):
        with pytest.raises(ValueError, match=f"remeasure.{name} must be an integer"):
            RemeasureConfig(**{name: value})
    with pytest.raises(ValueError, match="needs remeasure.top >= 1, got 0"):
        TopRemeasurement(preset("mmprl", "walker2d", "smoke"), RemeasureConfig())
    config = _remeasuring(preset("mmprl", "walker2d", "smoke"), top=50)
    text = describe(config, run_network(config), preset="smoke")
    assert ("the top 50 elites re-measured once, up to 2 a round, as the median of 3 "
            "fresh episodes") in text
    assert "re-measured" not in describe(preset("mmprl", "walker2d", "smoke"),
                                         run_network(config), preset="smoke")
    assert MMPRLConfig().remeasure.top == 0  # the paper's Algorithm 1 re-measures nothing


def test_remeasure_top_measures_until_the_whole_top_is_measured(monkeypatch):
    config = preset("mmprl", "walker2d", "smoke")
    archive, _ = _walker_archive([1.0, 20.0, 3.0, 15.0, 2.0])
    # every fresh episode of elite k walks k m (its tag)

    def fake_evaluate(template, params, envs, domain, transitions=False):
        tags = params["module", "body", "0", "weight"][:, 0, 0].numpy().astype(float)
        n = len(tags)
        return EvaluationResult(performance=tags, raw_descriptor=np.zeros((n, 6)),
                                episode_return=np.zeros(n), steps=np.ones(n, np.int64),
                                terminated=np.zeros(n, dtype=bool))

    monkeypatch.setattr("mmprl_rl.evaluation.evaluate_actors", fake_evaluate)
    cells, stored, after = remeasure_top(archive, config,
                                         RemeasureConfig(top=2, per_round=1, episodes=3))
    # the 20 m elite (tag 1) sinks to 1 m, which lets the 3 m one (tag 2) into the top 2;
    # the 15 m one (tag 3) stays there at 3 m; tag 2 then measures 2 m, level with the
    # unmeasured 2 m of tag 4, and the earlier inserted (tag 2) keeps the place: done
    assert [c[0] for c in cells.tolist()] == [1, 3, 2]
    assert stored.tolist() == [20.0, 15.0, 3.0] and after.tolist() == [1.0, 3.0, 2.0]
    assert pending_top_elites(archive, top=2, limit=9).shape == (0, 6)
    assert archive.best(with_snapshot=False).performance == 3.0


def test_remeasure_map_recipe_writes_a_corrected_copy_and_refuses_bad_input(tmp_path,
                                                                             capsys):
    base = preset("mmprl", "walker2d", "smoke")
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
    for argv, message in (
            (["--top", "0"], "--top must be >= 1, got 0"),
            ([], f"--out {str(tmp_path / 'out')!r} exists"),
    ):
        with pytest.raises(SystemExit) as info:
            recipe.main(["--map", str(run), "--out", str(tmp_path / "out"), *argv])
        assert info.value.code == 2
        assert message in capsys.readouterr().err


def test_jobs_in_one_lockstep_run_equal_the_jobs_run_alone():
    from mmprl_rl.envs import BatchedDomainEnv
    from mmprl_rl.evaluation import MedianJob, evaluate_median_jobs

    network = run_network(preset("mmprl", "walker2d", "smoke"))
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
    from mmprl_rl import evaluation

    calls: list[int] = []
    real = evaluation.evaluate_actors

    def counting(template, params, envs, domain, **kwargs):
        calls.append(len(envs))
        return real(template, params, envs, domain, **kwargs)

    monkeypatch.setattr(evaluation, "evaluate_actors", counting)
    return calls


def test_children_and_remeasures_share_one_lockstep_run_a_round(monkeypatch):
    base = preset("mmprl", "walker2d", "smoke")
    config = _remeasuring(base.replace(emitter=base.emitter.replace(
        iso_line=base.emitter.iso_line.replace(offspring=3))), top=3, per_round=2,
        episodes=2)
    emitter = config.emitter.build(config)
    try:
        archive, _ = _walker_archive([1.0, 5.0, 3.0])
        calls = count_evaluations(monkeypatch)
        candidates = emitter._driver_work(archive, emitter.offspring.propose(archive), 1)
        parts, (remeasured, stats, steps), challenged = candidates
        assert challenged is None  # remeasure.challengers is 0
        # one run: 3 children of 1 episode and 2 re-measured elites of 2 episodes
        assert calls == [3 + 2 * 2]
        assert len(parts[0]) == 3 and remeasured.cells.shape == (2, 6)
        assert stats["elites_remeasured"] == 2.0 and steps > 0
    finally:
        emitter.close()
