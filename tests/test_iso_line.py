"""Iso+line offspring beside MMPRL's agents: the operator, the rounds, determinism, resume."""

import csv
import re

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from mmprl_rl.archive import GridArchive
from mmprl_rl.cli import describe
from mmprl_rl.emitters import (
    IsoLineConfig,
    IsoLineOffspring,
    MMPRLConfig,
    iso_line_parameters,
)
from mmprl_rl.emitters.gaussian import parameter_keys
from mmprl_rl.envs import load_domain
from mmprl_rl.evaluation import EvaluationResult
from mmprl_rl.networks import (
    actor_from_params,
    build_actor,
    build_critic,
    critic_from_params,
    domain_network,
    run_network,
    snapshot_template,
)
from mmprl_rl.presets import preset
from mmprl_rl.qd import LoopConfig, QDLoop, RunConfig
from tests.recipes import load_benchmark
from tests.test_map_creation import (
    RecordingBackend,
    _archives_equal,
    whole_twin_and_resumed,
)


def _parents(n: int, seed: int) -> TensorDict:
    torch.manual_seed(seed)
    return torch.stack([TensorDict.from_module(build_actor(domain_network("walker2d")))
                        .detach().clone() for _ in range(n)])


def _flat(params: TensorDict, keys) -> torch.Tensor:
    return torch.cat([params.get(k).reshape(params.batch_size[0], -1) for k in keys], dim=1)


def test_iso_line_children_step_along_the_line_and_add_isotropic_noise():
    keys = parameter_keys(build_actor(domain_network("walker2d")))
    x, y = _parents(400, 0), _parents(400, 1)
    x_before = x.clone()
    gen = torch.Generator().manual_seed(0)
    # line only: child - x = l * (y - x) with one l per child, shared by every parameter
    child = iso_line_parameters(x, y, keys, iso_sigma=0.0, line_sigma=0.05, generator=gen)
    step, gap = _flat(child, keys) - _flat(x, keys), _flat(y, keys) - _flat(x, keys)
    line = (step * gap).sum(1) / (gap * gap).sum(1)  # least squares, per child
    torch.testing.assert_close(step, line[:, None] * gap, rtol=0, atol=1e-6)
    assert line.unique().numel() == 400
    assert abs(float(line.std()) - 0.05) < 0.006  # s.e. of the std over 400: 0.0018
    # iso only: i.i.d. N(0, iso^2) per parameter
    child = iso_line_parameters(x, y, keys, iso_sigma=0.01, line_sigma=0.0, generator=gen)
    diff = _flat(child, keys) - _flat(x, keys)
    assert float((diff != 0).float().mean()) > 0.999  # float32 may absorb a tiny draw
    assert abs(float(diff.std()) - 0.01) < 2e-4 and abs(float(diff.mean())) < 2e-4
    # buffers come from the first parent; the parents are left as they were
    assert torch.equal(child["module", "action_scale"], x["module", "action_scale"])
    assert (x == x_before).all()
    with pytest.raises(ValueError, match=r"parents of batch \[400\] and \[3\]"):
        iso_line_parameters(x, y[:3], keys, iso_sigma=0.1, line_sigma=0.1, generator=gen)


def test_bad_iso_line_settings_name_the_value():
    with pytest.raises(ValueError, match="iso_line.offspring must be >= 0, got -1"):
        IsoLineConfig(offspring=-1)
    with pytest.raises(ValueError, match="iso_line.line_sigma must be finite and >= 0, got nan"):
        IsoLineConfig(line_sigma=float("nan"))
    with pytest.raises(ValueError, match="iso_line.episodes must be >= 1, got 0"):
        IsoLineConfig(episodes=0)


def test_rounds_add_children_of_elites_after_the_agents_with_their_first_parents_critic(
        tmp_path):
    # no line step: a child is its first parent plus a little noise
    emitter = MMPRLConfig(num_agents=2, i_init=(100, 100),
                          iso_line=IsoLineConfig(offspring=3, iso_sigma=0.1, line_sigma=0.0))
    config = RunConfig("walker2d", emitter, loop=LoopConfig(
        total_map_updates=17, checkpoint_every=0, log_every=1, reevaluate_top=0))
    backend = RecordingBackend(2)
    elite_critics: list[set[float]] = []

    def record_map(report):
        elite_critics.append({e.snapshot["critic"]["module", "obs_branch", "weight"][0, 0]
                              .item() for e in run.archive})

    run = QDLoop(config, out_dir=tmp_path, tensorboard=False,
                 emitter=lambda cfg: cfg.emitter.build(cfg, backend=backend))
    offspring = run.emitter.offspring
    children: list[TensorDict] = []
    propose = offspring.propose
    offspring.propose = lambda archive: _keep(children, propose(archive))
    run.run(progress=False, callback=record_map)
    # round 1 has no map to draw from; then 2 agents and 3 children a round: 2 + 3 x 5
    assert run.map_updates == 17
    with open(tmp_path / "candidates.csv") as f:
        rows = list(csv.DictReader(f))
    by_round = [[int(r["agent_id"]) for r in rows if int(r["round"]) == k] for k in range(1, 5)]
    assert by_round == [[0, 1]] + [[0, 1, -1, -1, -1]] * 3
    switched = [int(line.split(",")[-1]) for line in
                (tmp_path / "metrics.csv").read_text().splitlines()[1:]]
    assert switched == [0, 3, 3, 3]  # the children descend from the map, no agent switched
    # each child carries the critic of an elite of the map before its round, the one
    # whose actor it varies (the tags match), and an actor that is no elite's: the
    # tagged weight moved by the noise
    assert len(children) == 3
    for k, batch in enumerate(children):
        for child in batch:
            critic_tag = child["critic"]["module", "obs_branch", "weight"][0, 0].item()
            assert critic_tag in elite_critics[k]
            actor_tag = child["actor"]["module", "body", "0", "weight"][0, 0].item()
            assert actor_tag != critic_tag and round(actor_tag) == critic_tag


def _keep(store: list, value):
    if value is not None:
        store.append(value.clone())
    return value


def _with_children(config: RunConfig, offspring: int) -> RunConfig:
    return config.replace(emitter=config.emitter.replace(
        iso_line=IsoLineConfig(offspring=offspring)))


def test_same_seed_same_map_and_resume_equals_uninterrupted_with_children(tmp_path):
    base = _with_children(preset("mmprl", "walker2d", "smoke"), 3)
    config = base.replace(loop=base.loop.replace(total_map_updates=20, checkpoint_every=2))
    whole, resumed = whole_twin_and_resumed(config, tmp_path, checkpoint_after=2, lost=1)
    resumed.run(progress=False)
    _archives_equal(whole.archive, resumed.archive)
    assert resumed.env_steps == whole.env_steps
    # every round after the first offered 2 agents' candidates and 3 children, once each:
    # 2 + 4 x 5 map updates (the last round passes the budget of 20)
    with open(tmp_path / "part" / "candidates.csv") as f:
        rows = list(csv.DictReader(f))
    assert resumed.map_updates == 22
    assert [int(r["map_update"]) for r in rows] == list(range(1, 23))
    assert sum(int(r["agent_id"]) == -1 for r in rows) == 3 * 4


def test_a_checkpoint_with_children_does_not_resume_without_them(tmp_path):
    config = _with_children(preset("mmprl", "walker2d", "smoke"), 2)
    with_children = config.emitter.build(config)
    without = preset("mmprl", "walker2d", "smoke")
    plain = without.emitter.build(without)
    try:
        with pytest.raises(ValueError, match="checkpoint has iso\\+line offspring, this "
                                             "run's iso_line.offspring is 0"):
            plain.load_state_dict(with_children.state_dict())
        with pytest.raises(ValueError, match="checkpoint lacks iso\\+line offspring, this "
                                             "run's iso_line.offspring is 2"):
            with_children.load_state_dict(plain.state_dict())
    finally:
        with_children.close()
        plain.close()


def test_offspring_screen_counts_each_childs_cell_once_and_leaves_the_map(tmp_path, capsys):
    run = QDLoop(preset("mmprl", "walker2d", "smoke"), out_dir=tmp_path, tensorboard=False)
    run.run(progress=False)
    run.emitter.close()
    before = (tmp_path / "map").stat().st_mtime_ns, sorted(p.name for p in
                                                           (tmp_path / "map").rglob("*"))
    screen = load_benchmark("offspring_screen")
    assert screen.main(["--map", str(tmp_path / "map"), "--children", "5", "--batch",
                        "2"]) == 0
    line = capsys.readouterr().out
    match = re.search(r"(\d+) children, new cells (\d+) .*improved (\d+)", line)
    assert match and int(match[1]) == 5
    assert int(match[2]) + int(match[3]) <= 5 and "iso+line (iso 0.005, line 0.05)" in line
    assert "scenario N, task {}" in line  # the map's own task (the smoke preset's)
    assert before == ((tmp_path / "map").stat().st_mtime_ns,
                      sorted(p.name for p in (tmp_path / "map").rglob("*")))
    with pytest.raises(SystemExit):
        screen.main(["--map", str(tmp_path / "map"), "--children", "0"])
    assert "--children and --batch must be >= 1, got 0 and 16" in capsys.readouterr().err
    assert screen.main(["--map", str(tmp_path / "map"), "--children", "3", "--batch", "3",
                        "--parents", "frontier"]) == 0
    assert "3 children" in capsys.readouterr().out
    assert screen.main(["--map", str(tmp_path / "map"), "--children", "2", "--batch", "2",
                        "--operator", "pg", "--pg-steps", "2", "--pg-state-policies",
                        "1"]) == 0
    assert "2 children" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        screen.main(["--map", str(tmp_path / "map"), "--operator", "pg", "--pg-steps", "-1"])
    assert ("--pg-steps must be >= 0, --pg-batch and --pg-state-policies >= 1 and --pg-lr "
            "> 0, got -1, 256, 32 and 0.001") in capsys.readouterr().err


def test_policy_gradient_children_climb_their_parents_own_critic():
    config = preset("mmprl", "walker2d", "smoke")
    network = run_network(config)
    archive = _tagged_archive(config, [np.full(6, 1), np.full(6, 3)])
    parents = archive.sample(2, generator=torch.Generator().manual_seed(0)).snapshots
    states = torch.randn(512, network.obs_dim, generator=torch.Generator().manual_seed(1))
    screen = load_benchmark("offspring_screen")

    def mean_q(snapshot, actor_params):
        actor = actor_from_params(network, actor_params).module
        critic = critic_from_params(network, snapshot["critic"]).module
        with torch.no_grad():
            return float(critic(states, actor(states)).mean())

    same = screen.policy_gradient_children(parents, network, states, steps=0, lr=1e-2,
                                           batch=64, generator=torch.Generator())
    assert (same == parents["actor"]).all()
    children = screen.policy_gradient_children(parents, network, states, steps=50, lr=1e-2,
                                               batch=64, generator=torch.Generator())
    for i in range(2):
        before, after = mean_q(parents[i], parents[i]["actor"]), mean_q(parents[i],
                                                                         children[i])
        assert after > before + 0.01, (i, before, after)  # each child climbs its own Q


def _tagged_archive(config: RunConfig, cells: list[np.ndarray]) -> GridArchive:
    """A Walker2D map whose elite ``k`` (slot order) has a critic tagged ``k``."""
    network = run_network(config)
    archive = GridArchive(load_domain("walker2d").DESCRIPTOR_SPACE, network_config=network,
                          domain="walker2d")
    space = archive.descriptor_space
    for k, cell in enumerate(cells):
        snapshot = snapshot_template(network)
        snapshot["critic"]["module", "obs_branch", "weight"][0, 0] = float(k)
        archive.add_single(snapshot, 1.0, space.value(cell))
    return archive


def test_frontier_parents_never_draw_an_elite_without_an_empty_neighbour(monkeypatch):
    config = preset("mmprl", "walker2d", "smoke")
    # one elite in the middle of the grid and its 12 face neighbours: the middle one has
    # no empty neighbour, each of the others 11
    middle = np.full(6, 2)
    cells = [middle] + [middle + step * np.eye(6, dtype=np.int64)[d]
                        for d in range(6) for step in (-1, 1)]
    archive = _tagged_archive(config, cells)
    assert archive.empty_neighbours().tolist() == [0] + [11] * 12

    def first_parents(parents: str) -> list[int]:
        # no noise, no line step: a child is its first parent, critic and actor
        offspring = IsoLineOffspring(config, IsoLineConfig(
            offspring=64, iso_sigma=0.0, line_sigma=0.0, parents=parents))
        children = offspring.propose(archive)
        return [int(t) for t in children["critic"]["module", "obs_branch", "weight"][:, 0, 0]]

    frontier, uniform = first_parents("frontier"), first_parents("uniform")
    assert 0 not in frontier and len(set(frontier)) >= 8
    assert 0 in uniform  # (12/13)^64 = 0.6 %: the middle elite is drawn when uniform
    # a map with no empty neighbour anywhere (a full grid, here pretended) draws uniformly
    monkeypatch.setattr(archive, "empty_neighbours", lambda: np.zeros(13, dtype=np.int64))
    assert 0 in first_parents("frontier")


def test_frontier_parents_are_checked_described_and_resume_bit_exact(tmp_path):
    with pytest.raises(ValueError, match="iso_line.parents must be one of uniform, "
                                         "frontier, got 'edge'"):
        IsoLineConfig(offspring=1, parents="edge")
    base = preset("mmprl", "walker2d", "smoke")
    config = base.replace(
        emitter=base.emitter.replace(iso_line=IsoLineConfig(offspring=3, parents="frontier")),
        loop=base.loop.replace(total_map_updates=20, checkpoint_every=2))
    assert ("3 iso+line children a round (iso 0.005, line 0.05, median of 1 episodes, "
            "frontier parents)" in describe(config, run_network(config), preset="smoke"))
    whole, resumed = whole_twin_and_resumed(config, tmp_path, checkpoint_after=2, lost=1)
    resumed.run(progress=False)
    _archives_equal(whole.archive, resumed.archive)
    assert resumed.env_steps == whole.env_steps


def test_a_child_of_k_episodes_is_offered_as_its_median_episode(monkeypatch):
    config = preset("mmprl", "walker2d", "smoke")
    offspring = IsoLineOffspring(config, IsoLineConfig(offspring=2, episodes=3))
    assert len(offspring.envs) == 6
    seen = {}

    def fake_evaluate(template, params, envs, domain, transitions=False):
        seen["rows"] = params.batch_size[0]
        seen["envs"] = len(envs)
        # child 0's episodes walk 5, 1, 3 m; child 1's 2, 9, 4 m
        return EvaluationResult(
            performance=np.array([5.0, 1.0, 3.0, 2.0, 9.0, 4.0]),
            raw_descriptor=np.arange(36, dtype=float).reshape(6, 6),
            episode_return=np.array([50.0, 10.0, 30.0, 20.0, 90.0, 40.0]),
            steps=np.array([1000, 10, 500, 100, 1000, 800]),
            terminated=np.zeros(6, dtype=bool))

    monkeypatch.setattr("mmprl_rl.evaluation.evaluate_actors", fake_evaluate)
    parents = _parents(2, 0)
    children = TensorDict({"actor": parents, "critic": TensorDict.from_module(
        build_critic(domain_network("walker2d"))).detach().expand(2).clone()}, [2])
    out = offspring.evaluate(children, iteration=7)
    assert seen == {"rows": 6, "envs": 6}  # each child repeated for its 3 episodes
    assert out.performance.tolist() == [3.0, 4.0]
    np.testing.assert_array_equal(out.raw_descriptor, np.arange(36.0).reshape(6, 6)[[2, 5]])
    assert out.episode_return.tolist() == [30.0, 40.0]
    assert out.env_steps == 3410 and out.iteration.tolist() == [7, 7]
    assert out.agent_id.tolist() == [-1, -1] and len(out.snapshots) == 2


def test_confirm_runs_fresh_episodes_only_for_children_whose_screen_would_enter(
        monkeypatch):
    config = preset("mmprl", "walker2d", "smoke")
    offspring = IsoLineOffspring(config, IsoLineConfig(offspring=3, episodes=3, confirm=True))
    assert len(offspring.envs) == 3 + 3 * 3  # 3 screens, then 3 simulations a child
    space = load_domain("walker2d").DESCRIPTOR_SPACE
    archive = GridArchive(space, network_config=run_network(config), domain="walker2d")
    full, empty = space.value(np.full(6, 2)), space.value(np.full(6, 4))
    archive.add_single(snapshot_template(run_network(config)), 5.0, full)
    env_index = {id(env): i for i, env in enumerate(offspring.envs)}
    calls = []
    # the screen: child 0 beats the elite (6 > 5), child 1 does not (4), child 2 finds an
    # empty cell (-1); then the fresh episodes of children 0 and 2
    replies = [np.array([6.0, 4.0, -1.0]), np.array([1.0, 7.0, 2.0, 0.5, 0.1, 0.3])]
    cells = [np.stack([full, full, empty]), np.stack([full] * 3 + [empty] * 3)]

    def fake_evaluate(template, params, envs, domain, transitions=False):
        calls.append((params.batch_size[0], [env_index[id(e)] for e in envs]))
        perf, desc = replies[len(calls) - 1], cells[len(calls) - 1]
        return EvaluationResult(performance=perf, raw_descriptor=desc,
                                episode_return=10 * perf, steps=np.full(len(perf), 100),
                                terminated=np.zeros(len(perf), dtype=bool))

    monkeypatch.setattr("mmprl_rl.evaluation.evaluate_actors", fake_evaluate)
    parents = _parents(3, 0)
    children = TensorDict({"actor": parents, "critic": TensorDict.from_module(
        build_critic(domain_network("walker2d"))).detach().expand(3).clone()}, [3])
    with pytest.raises(ValueError, match="iso_line.confirm needs the map"):
        offspring.evaluate(children, iteration=1)
    out = offspring.evaluate(children, iteration=7, archive=archive)
    assert calls == [(3, [0, 1, 2]), (6, [3, 4, 5, 9, 10, 11])]
    # the confirmed are offered as the median of their fresh episodes (the screen left
    # out), the other as its screening episode
    assert out.performance.tolist() == [2.0, 4.0, 0.3]
    assert out.episode_return.tolist() == [20.0, 40.0, 3.0]
    np.testing.assert_array_equal(out.raw_descriptor, np.stack([full, full, empty]))
    assert out.env_steps == 900 and out.train_stats["children_confirmed"] == 2.0
    assert len(archive) == 1 and archive.map_updates == 1  # the screen only reads the map


def test_confirmed_children_same_seed_same_map_resume_and_refuse_other_layouts(tmp_path):
    base = preset("mmprl", "walker2d", "smoke")
    config = base.replace(
        emitter=base.emitter.replace(iso_line=IsoLineConfig(offspring=3, episodes=2,
                                                            confirm=True)),
        loop=base.loop.replace(total_map_updates=20, checkpoint_every=2))
    whole, resumed = whole_twin_and_resumed(config, tmp_path, checkpoint_after=2, lost=1)
    resumed.run(progress=False)
    _archives_equal(whole.archive, resumed.archive)
    assert resumed.env_steps == whole.env_steps
    confirming = config.emitter.build(config)
    plain = _with_children(base, 3)
    plain_emitter = plain.emitter.build(plain)
    try:
        with pytest.raises(ValueError, match="checkpoint evaluates its children in 3 "
                                             "simulations, this run in 9 .*confirm true"):
            confirming.load_state_dict(plain_emitter.state_dict())
    finally:
        confirming.close()
        plain_emitter.close()
    with pytest.raises(ValueError, match="iso_line.confirm must be true or false, got 'yes'"):
        IsoLineConfig(offspring=1, confirm="yes")
    network = run_network(config)
    assert ("3 iso+line children a round (iso 0.005, line 0.05, 1 screening episode, the "
            "would-be elites the median of 2 fresh ones, uniform parents)"
            in describe(config, network, preset="smoke"))
    assert ("(iso 0.005, line 0.05, median of 1 episodes, uniform parents)"
            in describe(plain, network, preset="smoke"))


def test_candidate_origins_replays_offers_as_the_map_does(tmp_path, capsys):
    origins = load_benchmark("candidate_origins")
    offers = [  # (agent, distance, cell)
        (0, 1.0, "0 0"), (-1, 2.0, "0 0"), (1, 2.0, "0 0"),  # an equal one is not better
        (-1, 5.0, "1 0"), (1, 6.0, "1 0"), (0, 0.5, "1 1"), (-1, 9.0, "1 1")]
    path = tmp_path / "candidates.csv"
    path.write_text("round,map_update,agent_id,performance,cell\n" + "".join(
        f"1,{i + 1},{a},{d},{c}\n" for i, (a, d, c) in enumerate(offers)))
    owner, counts = origins.replay(path)
    assert owner == {"0 0": ("children", 2.0), "1 0": ("agents", 6.0),
                     "1 1": ("children", 9.0)}
    assert counts == {"agents: new cells": 2, "children: new cells": 1,
                      "children: replaced agents' elites": 2,
                      "agents: replaced children's elites": 1}
    assert origins.replay(path, until=3)[0] == {"0 0": ("children", 2.0)}
    assert origins.main(["--candidates", str(path), "--top", "2", "--cell", "1 0"]) == 0
    out = capsys.readouterr().out
    assert "the 2 best by stored distance: agents 1, children 1; the last at 6.00 m" in out
    assert "cell 1 0: agents, 6.00 m" in out
    # policy-gradient children (-2) and the greedy actor (-3) are producers of their own
    path.write_text("round,map_update,agent_id,performance,cell\n1,1,-2,1.0,0 0\n"
                    "1,2,-3,2.0,0 0\n1,3,-1,3.0,1 1\n")
    assert origins.replay(path) == ({"0 0": ("greedy", 2.0), "1 1": ("children", 3.0)}, {
        "pg: new cells": 1, "greedy: replaced pg children's elites": 1,
        "children: new cells": 1})
