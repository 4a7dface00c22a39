"""Iso+line children as a side emitter beside MMPRL's agents: the operator, the rounds in
one EmitterGroup, determinism, resume, refusals and the command line's description."""

import csv

import pytest
import torch
from tensordict import TensorDict

from mmprl_rl.cli import describe
from mmprl_rl.config import ConfigError, apply_overrides
from mmprl_rl.emitters import IsoLineConfig, IsoLineEmitter, MMPRLConfig, iso_line_parameters
from mmprl_rl.networks import build_actor, domain_network, parameter_keys, run_network
from mmprl_rl.presets import preset
from mmprl_rl.qd import EmitterGroup, LoopConfig, QDLoop, RunConfig
from tests.small_runs import agents_only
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
    with pytest.raises(ValueError, match="iso_line.offspring must be >= 1, got 0"):
        IsoLineConfig(offspring=0)
    with pytest.raises(ValueError, match="iso_line.line_sigma must be finite and >= 0, got nan"):
        IsoLineConfig(line_sigma=float("nan"))
    with pytest.raises(TypeError, match=r"IsoLineConfig.build: unknown options \['backend'\] "
                                        r"\(allowed: none\)"):
        IsoLineConfig().build(RunConfig("walker2d", IsoLineConfig()), backend=None)


def _with_children(config: RunConfig, offspring: int, **operator: float) -> RunConfig:
    return config.replace(side_emitters={"iso_line": IsoLineConfig(offspring=offspring,
                                                                   **operator)})


def test_rounds_add_children_of_elites_after_the_agents_with_their_first_parents_critic(
        tmp_path):
    # no line step: a child is its first parent plus a little noise
    config = _with_children(RunConfig("walker2d", MMPRLConfig(num_agents=2, i_init=(100, 100)),
                                      loop=LoopConfig(total_map_updates=17, checkpoint_every=0,
                                                      log_every=1, reevaluate_top=0)),
                            3, iso_sigma=0.1, line_sigma=0.0)
    backend = RecordingBackend(2)
    elite_critics: list[set[float]] = []

    def record_map(report):
        elite_critics.append({e.snapshot["critic"]["module", "obs_branch", "weight"][0, 0]
                              .item() for e in run.archive})

    run = QDLoop(config, out_dir=tmp_path, tensorboard=False,
                 emitter=lambda cfg: cfg.emitter.build(cfg, backend=backend))
    assert isinstance(run.emitter, EmitterGroup)
    assert list(run.emitter.emitters) == ["mmprl", "iso_line"]
    offspring = run.emitter.emitters["iso_line"]
    children: list[TensorDict] = []
    propose = offspring.propose
    offspring.propose = lambda archive: _keep(children, propose(archive))
    told: list[list[int]] = []
    offspring.tell = lambda part, result: told.append(result.status.tolist())
    run.run(progress=False, callback=record_map)
    # round 1 has no map to draw from; then 2 agents and 3 children a round: 2 + 3 x 5
    assert run.map_updates == 17
    with open(tmp_path / "candidates.csv") as f:
        rows = list(csv.DictReader(f))
    by_round = [[int(r["agent_id"]) for r in rows if int(r["round"]) == k] for k in range(1, 5)]
    assert by_round == [[0, 1]] + [[0, 1, -1, -1, -1]] * 3
    # the children's iteration is the round, as the agents' is
    assert [int(r["iteration"]) for r in rows if int(r["round"]) == 3] == [3] * 5
    # the emitter hears its own three statuses a round, the rows after the agents'
    statuses = [[int(r["status"]) for r in rows if int(r["round"]) == k][2:]
                for k in range(2, 5)]
    assert told == statuses
    switched = [int(line.split(",")[-1]) for line in
                (tmp_path / "metrics.csv").read_text().splitlines()[1:]]
    assert switched == [0, 3, 3, 3]  # the children descend from the map
    # each child carries the critic of an elite of the map before its round, the one
    # whose actor it varies (the tags match), and an actor that is no elite's: the
    # tagged weight moved by the noise
    assert len(children) == 3
    for k, batch in enumerate(children):
        for child in batch.snapshots:
            critic_tag = child["critic"]["module", "obs_branch", "weight"][0, 0].item()
            assert critic_tag in elite_critics[k]
            actor_tag = child["actor"]["module", "body", "0", "weight"][0, 0].item()
            assert actor_tag != critic_tag and round(actor_tag) == critic_tag


def _keep(store: list, value):
    if value is not None:
        store.append(value)
    return value


def test_same_seed_same_map_and_resume_equals_uninterrupted_with_children(tmp_path):
    base = _with_children(agents_only("walker2d"), 3)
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
    config = _with_children(agents_only("walker2d"), 2)
    config = config.replace(loop=config.loop.replace(total_map_updates=4, checkpoint_every=0))
    with_children = QDLoop(config, out_dir=tmp_path / "with", tensorboard=False)
    with_children.run(progress=False)
    without = apply_overrides(config, ["side_emitters.iso_line=null"])
    assert without.side_emitters == {}
    plain = QDLoop(without, out_dir=tmp_path / "without", tensorboard=False)
    try:
        with pytest.raises(KeyError):  # an MMPRL state is not a group's
            plain.emitter.load_state_dict(with_children.emitter.state_dict())
        group = QDLoop(config, out_dir=tmp_path / "again", tensorboard=False)
        renamed = with_children.emitter.state_dict()
        renamed["emitters"] = {"mmprl": renamed["emitters"]["mmprl"],
                               "kids": renamed["emitters"]["iso_line"]}
        with pytest.raises(ValueError, match=r"checkpoint has emitters \['mmprl', 'kids'\], "
                                             r"this run \['mmprl', 'iso_line'\]"):
            group.emitter.load_state_dict(renamed)
        group.emitter.close()
    finally:
        plain.emitter.close()


def test_children_are_described_and_bad_side_emitters_name_the_value():
    config = preset("mmprl", "walker2d", "demo")
    line = describe(config, run_network(config), preset="demo")
    assert "beside it iso_line: 16 iso+line children a round (iso 0.005, line 0.05)" in line
    assert "8 DDPG agents" in line and "I_init [900, 1800], FREQ 5" in line
    with pytest.raises(ValueError, match="side emitter name 'training'"):
        config.replace(side_emitters={"training": IsoLineConfig()})
    with pytest.raises(ValueError, match="side emitter name 'mmprl'"):
        config.replace(side_emitters={"mmprl": IsoLineConfig()})
    with pytest.raises(ConfigError, match="offspring must be >= 1, got 0"):
        apply_overrides(config, ["side_emitters.iso_line.offspring=0"])


def test_an_old_config_with_children_in_the_mmprl_emitter_reads_as_a_side_emitter():
    config = preset("mmprl", "walker2d", "demo")
    old = config.to_dict()
    del old["side_emitters"]
    old["emitter"]["iso_line"] = {"offspring": 16, "iso_sigma": 0.005, "line_sigma": 0.05,
                                  "episodes": 1, "confirm": False, "parents": "uniform"}
    old["emitter"]["remeasure"] = {"top": 0, "per_round": 2}
    assert RunConfig.from_dict(old) == config
    old["emitter"]["iso_line"]["parents"] = "frontier"
    with pytest.raises(ConfigError, match="emitter.iso_line.parents is 'frontier': that "
                                          "option left the library"):
        RunConfig.from_dict(old)


def test_children_alone_on_an_empty_map_say_what_is_missing(tmp_path):
    config = RunConfig("walker2d", IsoLineConfig(offspring=2),
                       loop=LoopConfig(total_map_updates=4, reevaluate_top=0))
    run = QDLoop(config, out_dir=tmp_path, tensorboard=False)
    with pytest.raises(ValueError, match="no emitter made a candidate: the map is empty"):
        run.step()
    run.emitter.close()
    with pytest.raises(TypeError, match="proposes offspring for an EmitterGroup"):
        IsoLineEmitter(config).ask(run.archive, max_candidates=1)
