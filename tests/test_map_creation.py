"""MMPRL map creation (Algorithm 1) in the QD loop: switching rule, elites re-selected,
determinism, resume, the recipe."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from mmprl_rl.archive import GridArchive
from mmprl_rl.emitters import MMPRLConfig, starts_from_map
from mmprl_rl.networks import build_actor, build_critic, domain_network
from mmprl_rl.qd import Candidates, LoopConfig, QDLoop, RunConfig
from mmprl_rl.qd.loop import CANDIDATE_FIELDS, REEVALUATION_CELL_FIELDS
from tests.small_runs import agents_only

ROOT = Path(__file__).resolve().parents[1]


def test_switching_rule_of_algorithm_1():
    # before I_init never from the map; after it, exactly every FREQ-th iteration
    i_init, freq = 10, 4
    from_map = [it for it in range(1, 40) if starts_from_map(it, i_init, freq)]
    assert from_map == [12, 16, 20, 24, 28, 32, 36]
    assert not any(starts_from_map(it, 100, 1) for it in range(1, 100))
    assert all(starts_from_map(it, 1, 1) for it in range(1, 20))


class RecordingBackend:
    """Stands in for the agents: fixed candidates, records the elites it is told to load."""

    def __init__(self, num_agents: int) -> None:
        self.num_agents = num_agents
        cfg = domain_network("walker2d")
        torch.manual_seed(0)
        self.snaps = torch.stack([TensorDict({
            "actor": TensorDict.from_module(build_actor(cfg)).detach().clone(),
            "critic": TensorDict.from_module(build_critic(cfg)).detach().clone()})
            for _ in range(num_agents)])
        self.calls: list[dict] = []
        self.rng = np.random.default_rng(0)

    def run_iteration(self, starts):
        self.calls.append(dict(starts))
        n = self.num_agents
        raw = self.rng.uniform(0, 400, size=(n, 6))
        snaps = self.snaps.clone()
        for i in range(n):  # tag actor and critic of each candidate with one unique id
            tag = float(1000 * len(self.calls) + i)
            snaps[i]["actor"]["module", "body", "0", "weight"][0, 0] = tag
            snaps[i]["critic"]["module", "obs_branch", "weight"][0, 0] = tag
        return Candidates(snapshots=snaps, performance=self.rng.normal(size=n),
                          raw_descriptor=raw, episode_return=np.zeros(n), env_steps=10,
                          agent_id=np.arange(n), iteration=np.zeros(n, dtype=np.int64),
                          from_map=len(starts))

    def state_dict(self, *, include_replay=False):
        return {"rng": self.rng.bit_generator.state}

    def load_state_dict(self, state):
        self.rng.bit_generator.state = state["rng"]

    def close(self):
        pass


def test_emitter_reselects_elites_with_actor_and_critic(tmp_path):
    config = RunConfig("walker2d", MMPRLConfig(num_agents=2, i_init=(3, 5), freq=2),
                       loop=LoopConfig(total_map_updates=20, checkpoint_every=0, log_every=1))
    backend = RecordingBackend(2)
    run = QDLoop(config, out_dir=tmp_path, tensorboard=False,
                 emitter=lambda cfg: cfg.emitter.build(cfg, backend=backend))
    run.run(progress=False)
    # iterations 1..10; agent 0 from the map at 4, 6, 8, 10; agent 1 at 6, 8, 10
    switched = [sorted(c) for c in backend.calls]
    assert switched == [[], [], [], [0], [], [0, 1], [], [0, 1], [], [0, 1]]
    # every loaded start is an elite of the map then, its actor AND critic together
    for call in backend.calls:
        for start in call.values():
            assert set(start.keys()) == {"actor", "critic"}
            actor_tag = start["actor"]["module", "body", "0", "weight"][0, 0].item()
            critic_tag = start["critic"]["module", "obs_branch", "weight"][0, 0].item()
            assert actor_tag == critic_tag and actor_tag >= 1000
    rows = (tmp_path / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 11 and rows[-1].split(",")[2] == "20"
    # the archive records who made each elite and when (agent, iteration, map update)
    for elite in run.archive:
        assert elite.agent_id in (0, 1) and 1 <= elite.iteration <= 10


def _archives_equal(a: GridArchive, b: GridArchive) -> None:
    assert len(a) == len(b)
    for ea, eb in zip(a, b, strict=True):
        assert ea.cell == eb.cell and ea.performance == eb.performance
        np.testing.assert_array_equal(ea.raw_descriptor, eb.raw_descriptor)
        assert (ea.snapshot == eb.snapshot).all()


def whole_twin_and_resumed(config: RunConfig, tmp_path: Path, *, checkpoint_after: int,
                           lost: int) -> tuple[QDLoop, QDLoop]:
    """A whole run, checked equal to its twin (same seed, same map), and a copy stopped
    ``lost`` rounds after its round-``checkpoint_after`` checkpoint, then resumed in a new
    loop (not run yet)."""
    whole = QDLoop(config, out_dir=tmp_path / "whole", tensorboard=False)
    whole.run(progress=False)
    twin = QDLoop(config, out_dir=tmp_path / "twin", tensorboard=False)
    twin.run(progress=False)
    _archives_equal(whole.archive, twin.archive)
    part = QDLoop(config, out_dir=tmp_path / "part", tensorboard=False)
    for _ in range(checkpoint_after):
        part.step()
    part.checkpoint()
    for _ in range(lost):  # work after the checkpoint is lost by the "kill"
        part.step()
    part.emitter.close()
    del part
    return whole, QDLoop.resume(tmp_path / "part", tensorboard=False)


def test_same_seed_same_map_and_resume_equals_uninterrupted(tmp_path):
    base = agents_only("walker2d")
    config = base.replace(loop=base.loop.replace(total_map_updates=12, checkpoint_every=3))
    whole, resumed = whole_twin_and_resumed(config, tmp_path, checkpoint_after=3, lost=2)
    assert resumed.round == 3 and resumed.emitter.iteration == 3
    resumed.run(progress=False)
    _archives_equal(whole.archive, resumed.archive)
    assert resumed.env_steps == whole.env_steps
    # another seed, another map
    other = QDLoop(config.replace(seed=1), out_dir=tmp_path / "other", tensorboard=False)
    other.run(progress=False)
    assert [e.performance for e in other.archive] != [e.performance for e in whole.archive]


@pytest.mark.slow
@pytest.mark.parametrize("domain", ["walker2d", "hexapod"])
def test_smoke_recipe_end_to_end(tmp_path, domain):
    out = tmp_path / domain
    cmd = [sys.executable, str(ROOT / "recipes" / f"mmprl_{domain}.py"), "--preset", "smoke",
           "--out", str(out), "--no-progress"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads(proc.stdout[proc.stdout.index("{"):])
    # a user's smoke map shows something: its children spread it over 10 cells and more
    # (20-50 on the seeds measured, docs/map_creation.md "Smoke maps")
    assert summary["num_elites"] >= 10
    assert json.loads((out / "config.json").read_text())["domain"] == domain
    assert GridArchive.load(out / "map", expected_domain=domain).stats.num_elites \
        == summary["num_elites"]
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert again.returncode != 0 and "--resume" in (again.stderr + again.stdout)


def test_candidates_of_agent_groups_join_in_order_with_counts_summed():
    def part(n, loss, errors, first):
        return Candidates(snapshots=TensorDict({"x": torch.arange(first, first + n)},
                                               batch_size=[n]),
                          performance=np.arange(first, first + n, dtype=float),
                          raw_descriptor=np.zeros((n, 6)), episode_return=np.zeros(n),
                          env_steps=10 * n, agent_id=np.arange(first, first + n),
                          iteration=np.ones(n, dtype=np.int64), from_map=1,
                          train_stats={"loss": loss, "physics_errors": errors})

    joined = Candidates.concatenate([part(1, 1.0, 1.0, 0), part(3, 3.0, 2.0, 1)])
    assert joined.agent_id.tolist() == [0, 1, 2, 3] and joined.env_steps == 40
    assert joined.from_map == 2 and torch.equal(joined.snapshots["x"], torch.arange(4))
    assert joined.train_stats == {"loss": 2.5, "physics_errors": 3.0}
    with pytest.raises(ValueError, match="at least one part"):
        Candidates.concatenate([])


def test_candidates_csv_records_every_offer_and_resumes_once(tmp_path):
    import csv

    def read(run_dir):
        with open(tmp_path / run_dir / "candidates.csv", newline="") as handle:
            return list(csv.DictReader(handle))

    config = agents_only("walker2d")
    run = QDLoop(config, out_dir=tmp_path / "run", tensorboard=False)
    run.run(progress=False)
    rows = read("run")
    assert tuple(rows[0]) == CANDIDATE_FIELDS
    assert [int(r["map_update"]) for r in rows] == list(range(1, run.map_updates + 1))
    assert {int(r["round"]) for r in rows} == set(range(1, run.round + 1))
    # no elite is ever removed: the NEW offers are the map's elites, and each elite is the
    # last added offer of its cell, with its distance and its raw descriptor
    assert sum(r["status"] == "2" for r in rows) == len(run.archive)
    last_added = {r["cell"]: r for r in rows if r["status"] != "0"}
    columns = run.archive.as_columns()
    for cell, perf, raw in zip(columns["cell"].tolist(), columns["performance"],
                               columns["raw_descriptor"], strict=True):
        row = last_added[" ".join(map(str, cell))]
        assert float(row["performance"]) == pytest.approx(perf, rel=1e-12)
        assert [float(v) for v in row["raw_descriptor"].split()] == pytest.approx(
            raw.tolist(), rel=1e-5)
        assert tuple(run.archive.cell_of(raw)) == tuple(cell)
    # killed after round 4, resumed from its round-3 checkpoint: round 4's rows once
    part = QDLoop(config, out_dir=tmp_path / "part", tensorboard=False)
    for _ in range(4):
        part.step()
        if part.round == 2:
            part.checkpoint()
    part.emitter.close()
    assert max(int(r["round"]) for r in read("part")) == 4
    QDLoop.resume(tmp_path / "part", tensorboard=False).run(progress=False)
    assert read("part") == rows


def test_reevaluation_records_fresh_episodes_and_leaves_the_map_alone(tmp_path):
    import csv

    from mmprl_rl.sim.reevaluation import reevaluate

    base = agents_only("walker2d")
    config = base.replace(loop=base.loop.replace(
        total_map_updates=12, checkpoint_every=3, reevaluate_every=2, reevaluate_top=3,
        reevaluate_episodes=2))
    run = QDLoop(config, out_dir=tmp_path / "run", tensorboard=False)
    run.run(progress=False)
    plain = QDLoop(config.replace(loop=config.loop.replace(reevaluate_top=0)),
                   out_dir=tmp_path / "plain", tensorboard=False)
    plain.run(progress=False)
    _archives_equal(run.archive, plain.archive)  # re-evaluating changes nothing
    assert not (tmp_path / "plain" / "reevaluation.csv").exists()
    assert not (tmp_path / "plain" / "reevaluation_cells.csv").exists()

    def read(run_dir, name):
        with open(tmp_path / run_dir / name, newline="") as handle:
            return list(csv.DictReader(handle))

    rows = read("run", "reevaluation.csv")
    assert [int(r["round"]) for r in rows] == [2, 4, 6]  # every 2 rounds; the end is one
    fresh = reevaluate(run.archive, top=3, episodes=2)
    assert float(rows[-1]["best_median"]) == pytest.approx(fresh.best_median)
    # per elite: one row each of every re-evaluation, the last one's equal to `fresh`
    cells = read("run", "reevaluation_cells.csv")
    assert tuple(cells[0]) == REEVALUATION_CELL_FIELDS
    assert [(r["round"], r["map_updates"]) for r in cells] == [
        (r["round"], r["map_updates"]) for r in rows for _ in range(int(r["top"]))]
    last = [r for r in cells if r["round"] == "6"]
    assert [r["cell"] for r in last] == [" ".join(map(str, c)) for c in fresh.cells.tolist()]
    for key, values in (("stored", fresh.stored), ("median", fresh.medians),
                        ("mean", fresh.means)):
        assert [float(r[key]) for r in last] == pytest.approx(values.tolist(), rel=1e-12)
    assert {r["episodes"] for r in cells} == {"2"}
    from mmprl_rl.report.data import cell_reevaluation_data

    shown = cell_reevaluation_data(tmp_path / "run", run.archive.as_columns(),
                                   shape=run.archive.grid_shape, map_updates=run.map_updates)
    slot = {tuple(c): k for k, c in enumerate(run.archive.as_columns()["cell"].tolist())}
    for cell, median in zip(fresh.cells.tolist(), fresh.medians, strict=True):
        assert shown["reevaluated_median"][slot[tuple(cell)]] == pytest.approx(median, abs=1e-4)
        assert shown["reevaluated_map_update"][slot[tuple(cell)]] == run.map_updates
    assert float(rows[-1]["stored_best"]) == pytest.approx(run.archive.stats.obj_max)
    assert run.summary()["reevaluated"]["best_median"] == pytest.approx(fresh.best_median)
    from mmprl_rl.viz.plotting import plot_map_quality

    figure = plot_map_quality(tmp_path / "run", tmp_path / "quality.png")
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and figure.stat().st_size > 10_000
    # resumed after its round-3 checkpoint: rows after round 3 are written once again
    part = QDLoop(config, out_dir=tmp_path / "part", tensorboard=False)
    for _ in range(4):
        part.step()
        if part.round % 2 == 0:
            part.reevaluate()
        if part.round == 3:
            part.checkpoint()
    part.emitter.close()
    assert {r["round"] for r in read("part", "reevaluation_cells.csv")} == {"2", "4"}
    resumed = QDLoop.resume(tmp_path / "part", tensorboard=False)
    resumed.run(progress=False)
    again = read("part", "reevaluation.csv")
    assert [int(r["round"]) for r in again] == [2, 4, 6]
    assert [r["best_median"] for r in again] == [r["best_median"] for r in rows]
    assert read("part", "reevaluation_cells.csv") == cells  # round 4's rows once
