"""Challengers of measured elites: held, measured the next round, then offered as their
median; the archive stores how many episodes a candidate's performance is the median of;
determinism and resume with challengers; the settings' errors."""

import csv

import numpy as np
import pytest
import torch

from mmprl_rl.archive import AddStatus
from mmprl_rl.cli import describe
from mmprl_rl.emitters import Challengers, RemeasureConfig
from mmprl_rl.emitters.challengers import measured_cell_bests
from mmprl_rl.evaluation import EvaluationResult
from mmprl_rl.networks import run_network
from mmprl_rl.presets import preset
from mmprl_rl.qd import Candidates, Remeasured
from tests.test_archive import SPACE2, centre, make_archive, random_snapshots
from tests.test_map_creation import _archives_equal, whole_twin_and_resumed
from tests.test_remeasure import _walker_archive, count_evaluations

SMOKE = preset("mmprl", "walker2d", "smoke")


def _cell(k: int) -> np.ndarray:
    """The cell of ``_walker_archive``'s elite ``k``."""
    return np.array([k % 5, k // 5 % 5, 0, 0, 0, 0])


def _candidates(archive, cells: list[int], performance: list[float], *,
                measured: list[int] | None = None, remeasured: Remeasured | None = None
                ) -> Candidates:
    """Candidates for the cells of ``_walker_archive``'s elites ``cells``; candidate i's
    actor is elite ``cells[i]``'s with its tag (first weight) set to 100 + i."""
    snapshots = [archive.snapshot(tuple(_cell(k))).clone() for k in cells]
    for i, snapshot in enumerate(snapshots):
        snapshot["actor", "module", "body", "0", "weight"][0, 0] = 100.0 + i
    n = len(cells)
    space = archive.descriptor_space
    return Candidates(snapshots=torch.stack(snapshots),
                      performance=np.asarray(performance, dtype=np.float64),
                      raw_descriptor=np.stack([space.value(_cell(k)) for k in cells]),
                      episode_return=np.arange(n, dtype=np.float64), env_steps=7,
                      agent_id=np.arange(n, dtype=np.int64), iteration=np.ones(n, np.int64),
                      remeasured=remeasured,
                      measured_episodes=None if measured is None else np.asarray(measured))


def test_the_archive_stores_how_many_episodes_a_candidates_performance_is_the_median_of():
    archive = make_archive()
    result = archive.add(random_snapshots(2, 0), [1.0, 2.0],
                         np.stack([centre(SPACE2, (0, 0)), centre(SPACE2, (1, 1))]),
                         remeasured_episodes=np.array([0, 3]))
    assert result.status.tolist() == [AddStatus.NEW, AddStatus.NEW]
    assert archive.elite((0, 0)).remeasured_episodes == 0
    assert archive.elite((1, 1)).remeasured_episodes == 3
    with pytest.raises(ValueError, match=r"remeasured_episodes must be >= 0, got \[-1\]"):
        archive.add(random_snapshots(1, 1), [5.0], centre(SPACE2, (2, 2))[None],
                    remeasured_episodes=-1)
    with pytest.raises(ValueError, match="remeasured_episodes must hold integers"):
        archive.add(random_snapshots(1, 1), [5.0], centre(SPACE2, (2, 2))[None],
                    remeasured_episodes=np.array([1.5]))
    assert len(archive) == 2 and (2, 2) not in archive


def test_measured_cell_bests_reads_the_map_and_the_rounds_remeasures():
    archive, _ = _walker_archive([1.0, 20.0, 3.0, 15.0])
    archive.remeasure([_cell(1)], [4.0], episodes=3)
    flat = [int(np.ravel_multi_index(tuple(_cell(k)), archive.grid_shape)) for k in range(4)]
    bests = measured_cell_bests(archive, None)
    assert bests[flat[1]] == 4.0 and np.isnan(bests[[flat[0], flat[2], flat[3]]]).all()
    assert np.count_nonzero(~np.isnan(bests)) == 1
    this_round = Remeasured(cells=np.array([_cell(3)]), performance=np.array([9.0]),
                            episodes=3)
    bests = measured_cell_bests(archive, this_round)
    assert bests[flat[3]] == 9.0 and bests[flat[1]] == 4.0


def test_hold_takes_out_the_one_episode_candidates_that_beat_a_measured_elite():
    archive, _ = _walker_archive([1.0, 20.0, 3.0, 15.0, 2.0])
    archive.remeasure([_cell(1)], [4.0], episodes=3)  # the 20 m elite measured at 4 m
    this_round = Remeasured(cells=np.array([_cell(3)]), performance=np.array([9.0]),
                            episodes=3)  # the 15 m one at 9 m, stored before the offer
    challengers = Challengers(SMOKE, RemeasureConfig(top=3, episodes=3, challengers=2))
    assert len(challengers.envs) == 6 and len(challengers) == 0
    candidates = _candidates(
        archive, [1, 1, 0, 3, 3, 1, 2],
        # 0: beats the median 4 (not the stored 20): a challenger; 1: does not beat it;
        # 2: an unmeasured cell; 3: beats the round's 9 m median; 4: a measured candidate
        # (median against median); 5: the best challenger; 6: an unmeasured cell
        [6.0, 3.0, 50.0, 10.0, 12.0, 8.0, 2.5], measured=[0, 0, 0, 0, 3, 0, 0],
        remeasured=this_round)
    kept, stats = challengers.hold(candidates, archive)
    # three challengers (0, 3, 5), room for 2: the best two by their episode (5, 3)
    assert stats == {"challengers_held": 2.0, "challengers_dropped": 1.0}
    assert kept.performance.tolist() == [3.0, 50.0, 12.0, 2.5]
    assert kept.agent_id.tolist() == [1, 2, 4, 6] and kept.measured_episodes.tolist() == \
        [0, 0, 3, 0]
    assert kept.remeasured is this_round and kept.env_steps == 7
    assert len(challengers) == 2
    assert challengers.held["agent_id"].tolist() == [3, 5]  # in their order
    with pytest.raises(RuntimeError, match="still held"):
        challengers.hold(candidates, archive)

    job = challengers.job()
    tags = job.actor_params["module", "body", "0", "weight"][:, 0, 0].tolist()
    assert tags == [103.0, 105.0] and len(job.envs) == 6 and job.episodes == 3
    # challenger 3's fresh episodes: median 7 (below the 9 m elite); 5's: median 5
    # (above the 4 m elite); the median episode's own descriptor comes with it
    median = EvaluationResult(performance=np.array([7.0, 5.0]),
                              raw_descriptor=np.stack([archive.descriptor_space.value(_cell(3)),
                                                       archive.descriptor_space.value(_cell(1))]),
                              episode_return=np.array([70.0, 50.0]),
                              steps=np.array([1000, 500]), terminated=np.zeros(2, bool))
    every = EvaluationResult(performance=np.zeros(6), raw_descriptor=np.zeros((6, 6)),
                             episode_return=np.zeros(6), steps=np.full(6, 100),
                             terminated=np.zeros(6, bool))
    offered, stats = challengers.offer((median, every))
    assert len(challengers) == 0 and challengers.job() is None
    assert stats == {"challengers_measured": 2.0,
                     "challenger_drop": pytest.approx(((10 - 7) + (8 - 5)) / 2)}
    assert offered.performance.tolist() == [7.0, 5.0]
    assert offered.measured_episodes.tolist() == [3, 3] and offered.env_steps == 600
    assert offered.agent_id.tolist() == [3, 5] and offered.episode_return.tolist() == \
        [70.0, 50.0]
    archive.remeasure([_cell(3)], [9.0], episodes=3)
    result = archive.add(offered.snapshots, offered.performance, offered.raw_descriptor,
                         remeasured_episodes=offered.measured_episodes)
    assert result.status.tolist() == [AddStatus.NOT_ADDED, AddStatus.IMPROVE_EXISTING]
    entered = archive.elite(tuple(_cell(1)))
    assert entered.performance == 5.0 and entered.remeasured_episodes == 3
    assert archive.elite(tuple(_cell(3))).performance == 9.0
    assert challengers.offer(None) == (None, {"challengers_measured": 0.0})


def test_hold_passes_a_round_without_challengers_unchanged():
    archive, _ = _walker_archive([1.0, 20.0])
    challengers = Challengers(SMOKE, RemeasureConfig(top=3, challengers=1))
    candidates = _candidates(archive, [0, 1], [30.0, 30.0])  # nothing measured yet
    kept, stats = challengers.hold(candidates, archive)
    assert kept is candidates and len(challengers) == 0
    assert stats == {"challengers_held": 0.0, "challengers_dropped": 0.0}


def _challenging(config, **settings):
    emitter = config.emitter.replace(remeasure=RemeasureConfig(**settings),
                                     iso_line=config.emitter.iso_line.replace(offspring=4))
    return config.replace(emitter=emitter)


def test_same_seed_same_map_and_resume_with_challengers_and_refusals(tmp_path):
    config = _challenging(SMOKE, top=4, per_round=2, episodes=2, challengers=2)
    config = config.replace(loop=config.loop.replace(total_map_updates=60, checkpoint_every=2))
    whole, resumed = whole_twin_and_resumed(config, tmp_path, checkpoint_after=4, lost=2)
    resumed.run(progress=False)
    _archives_equal(whole.archive, resumed.archive)
    assert resumed.env_steps == whole.env_steps
    np.testing.assert_array_equal(whole.archive.as_columns()["remeasured_episodes"],
                                  resumed.archive.as_columns()["remeasured_episodes"])
    with open(tmp_path / "whole" / "logs" / "torchrl" / "scalars" /
              "train" / "challengers_held.csv") as f:
        held = sum(float(row[1]) for row in csv.reader(f))
    assert held > 0  # the rule acted in this run
    plain = _challenging(SMOKE, top=4)
    emitters = [c.emitter.build(c) for c in (plain, config, _challenging(
        SMOKE, top=4, episodes=2, challengers=1))]
    try:
        with pytest.raises(ValueError, match="checkpoint holds challengers, this run's "
                                             "remeasure.challengers is 0"):
            emitters[0].load_state_dict(emitters[1].state_dict())
        with pytest.raises(ValueError, match="checkpoint does not hold challengers"):
            emitters[1].load_state_dict(emitters[0].state_dict())
        with pytest.raises(ValueError, match="measures its challengers in 4 simulations, "
                                             "this run in 2 .*challengers 1, episodes 2"):
            emitters[2].load_state_dict(emitters[1].state_dict())
    finally:
        for emitter in emitters:
            emitter.close()


def test_challenger_settings_are_checked_and_described():
    with pytest.raises(ValueError, match="remeasure.challengers must be an integer >= 0"):
        RemeasureConfig(top=3, challengers=-1)
    with pytest.raises(ValueError, match="remeasure.challengers 2 needs remeasure.top >= 1"):
        RemeasureConfig(challengers=2)
    with pytest.raises(ValueError, match="needs remeasure.challengers >= 1, got 0"):
        Challengers(SMOKE, RemeasureConfig(top=3))
    config = _challenging(SMOKE, top=50, challengers=4)
    text = describe(config, run_network(config), preset="smoke")
    assert "up to 4 challengers of measured elites measured a round with 3 fresh" in text
    assert "challengers" not in describe(_challenging(SMOKE, top=50), run_network(config),
                                         preset="smoke")


class _MeasuredRound:
    """Offers one candidate, the median of 3 fresh episodes."""

    def __init__(self, cell) -> None:
        self.cell = cell

    def __call__(self, archive, *, max_candidates):
        return Candidates(snapshots=random_snapshots(1, 5), performance=np.array([4.0]),
                          raw_descriptor=centre(SPACE2, self.cell)[None],
                          episode_return=np.zeros(1), env_steps=10,
                          agent_id=np.zeros(1, np.int64), iteration=np.ones(1, np.int64),
                          measured_episodes=np.array([3]))


def test_the_loop_stores_a_candidates_measured_episodes(tmp_path):
    from mmprl_rl.qd import QDLoop
    from tests.test_remeasure import _archive_of, _OneRound

    emitter = _OneRound((1, 1))
    emitter.ask = _MeasuredRound((1, 1))
    loop = QDLoop(SMOKE, out_dir=tmp_path, emitter=emitter, tensorboard=False)
    loop.archive = _archive_of({(1, 1): 2.0})
    loop.step()
    elite = loop.archive.elite((1, 1))
    assert elite.performance == 4.0 and elite.remeasured_episodes == 3
    joined = Candidates.concatenate([_MeasuredRound((0, 0))(None, max_candidates=1),
                                     emitter.ask(None, max_candidates=1)])
    assert joined.measured_episodes.tolist() == [3, 3]


def test_challengers_share_the_rounds_lockstep_run(monkeypatch):
    config = _challenging(SMOKE, top=3, per_round=2, episodes=2, challengers=2)
    emitter = config.emitter.build(config)
    try:
        archive, _ = _walker_archive([1.0, 5.0, 3.0])
        archive.remeasure([_cell(1)], [2.0], episodes=2)
        emitter.challengers.hold(_candidates(archive, [1], [4.0]), archive)
        calls = count_evaluations(monkeypatch)
        parts, measured, (offered, stats) = emitter._driver_work(
            archive, emitter.offspring.propose(archive), 1)
        # one run: 4 children of 1 episode, 2 re-measured elites and 1 challenger of 2
        assert calls == [4 + 2 * 2 + 1 * 2]
        assert len(parts[0]) == 4 and len(measured[0]) == 2 and len(offered) == 1
        assert stats["challengers_measured"] == 1.0
    finally:
        emitter.close()
