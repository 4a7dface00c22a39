"""Typed nested configuration: round trips, overrides from files and --set, clear errors."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from typing import Any, ClassVar

import pytest

from mmprl_rl.agents import DDPG_PRESETS, DDPGConfig
from mmprl_rl.cli import main
from mmprl_rl.config import ConfigError, apply_overrides, load_file, merge
from mmprl_rl.emitters import GaussianConfig, MMPRLConfig, StandaloneDDPGConfig
from mmprl_rl.presets import PRESETS, preset
from mmprl_rl.qd import EmitterConfig, RunConfig
from tests.small_runs import AGENTS_ONLY, agents_only


def test_every_preset_survives_json_and_back():
    for method, domains in PRESETS.items():
        for domain, names in domains.items():
            for name, config in names.items():
                data = json.loads(json.dumps(config.to_dict()))
                assert RunConfig.from_dict(data) == config, (method, domain, name)
                assert data["emitter"]["kind"] == type(config.emitter).kind


def test_the_paper_preset_is_the_papers_algorithm_1():
    paper = preset("mmprl", "walker2d", "paper")
    em = paper.emitter
    assert isinstance(em, MMPRLConfig)
    assert (em.num_agents, em.i_init, em.steps_per_iteration) == (
        8, (10_000,) * 4 + (20_000,) * 4, 1000)
    assert em.ddpg == DDPGConfig() == DDPG_PRESETS["paper"]
    assert (em.ddpg.lr_actor, em.ddpg.lr_critic, em.ddpg.gamma, em.ddpg.tau,
            em.ddpg.buffer_size, em.ddpg.updates_per_block, em.ddpg.batch_size) == (
        1e-4, 1e-4, 0.99, 0.01, 2_000_000, 1000, 1)
    assert paper.loop.total_map_updates == 321_000
    assert preset("mmprl", "hexapod", "paper").loop.total_map_updates == 61_000


def test_the_walker2d_demo_is_the_long_runs_first_rounds():
    # docs/results.md compares the demo with the long run at the demo's rounds: the
    # presets may differ only in the loop's budget and records (the agents never read the
    # map in the demo, so the demo's map is the long run's at round 500)
    demo, long = (preset("mmprl", "walker2d", name) for name in ("demo", "long"))
    assert list(demo.side_emitters) == ["iso_line"]
    children = demo.side_emitters["iso_line"]
    assert children.offspring == 16
    assert demo.replace(loop=long.loop) == long
    per_round = demo.emitter.num_agents + children.offspring
    iterations = demo.loop.total_map_updates // per_round
    assert iterations == 500 < long.loop.total_map_updates // per_round == 1800
    assert min(demo.emitter.i_init) > iterations  # no demo agent starts from the map


def test_the_quick_presets_are_the_demos_cut_short():
    # docs/results.md, "A first look": quick is the demo's agents (and the Walker2D's the
    # demo's first 70 rounds, so its map is the demo's at round 70)
    walker, walker_demo = (preset("mmprl", "walker2d", n) for n in ("quick", "demo"))
    assert walker.replace(loop=walker_demo.loop) == walker_demo
    per_round = walker.emitter.num_agents + walker.side_emitters["iso_line"].offspring
    assert walker.loop.total_map_updates == 70 * per_round
    hexapod, hexapod_demo = (preset("mmprl", "hexapod", n) for n in ("quick", "demo"))
    assert hexapod.emitter == hexapod_demo.emitter
    assert hexapod.task_kwargs == hexapod_demo.task_kwargs == {"terrain": "stairs",
                                                               "reward": "gym_ant"}
    per_round = hexapod.emitter.num_agents + hexapod.side_emitters["iso_line"].offspring
    assert hexapod.loop.total_map_updates == 24 * per_round
    assert 24 < min(hexapod.emitter.i_init)  # no agent starts from the map in 5 minutes


def test_dotted_overrides_reach_nested_fields_and_keep_the_rest():
    config = preset("mmprl", "walker2d", "demo")
    changed = apply_overrides(config, ["emitter.ddpg.batch_size=128", "seed=3",
                                       "loop.total_env_steps=null", "emitter.freq=7",
                                       "emitter.ddpg.noise.stages=[[10, 0.2], [null, 0.05]]",
                                       "task_kwargs.reset_noise_scale=0.01",
                                       "emitter.ddpg.lr_actor=1e-3", "emitter.ddpg.tau=5e-3"])
    assert changed.emitter.ddpg.batch_size == 128 and changed.seed == 3
    assert changed.emitter.freq == 7
    assert (changed.emitter.ddpg.lr_actor, changed.emitter.ddpg.tau) == (1e-3, 5e-3)
    assert changed.emitter.ddpg.noise.stages == ((10, 0.2), (None, 0.05))
    assert changed.task_kwargs == {"reset_noise_scale": 0.01}
    assert changed.emitter.ddpg.lr_actor == config.emitter.ddpg.lr_actor
    assert changed.emitter.i_init == config.emitter.i_init


def test_null_removes_a_side_emitter_and_is_no_change_where_there_is_none():
    demo = preset("mmprl", "walker2d", "demo")
    alone = apply_overrides(demo, ["side_emitters.iso_line=null"])
    assert alone.side_emitters == {} and alone.emitter == demo.emitter
    # a resumed run's command line repeats the flag on a config without the entry
    assert apply_overrides(alone, ["side_emitters.iso_line=null"]) == alone
    assert merge(alone, {"side_emitters": {"iso_line": None}}) == alone


@pytest.mark.parametrize("assignment, message", [
    ("emitter.ddpg.batch_siz=1", "has no field 'batch_siz'; fields: lr_actor"),
    ("emitter.ddpg.batch_size=many", "emitter.ddpg.batch_size: expected an integer, got 'many'"),
    ("emitter.ddpg.newest=latest", "'latest' is not allowed; allowed: 'completed', 'current'"),
    ("emitter.ddpg.lr_actor=-1", "lr_actor must be > 0, got -1"),
    ("emitter.i_init=[1, 2]", "i_init needs one value per agent (8)"),
    ("seed", "expected KEY=VALUE"),
    ("seed.x=1", "seed is a value, not a group of fields"),
    # the known kinds follow (tests register kinds of their own): the library's are
    # checked by test_the_library_kinds_register_through_entry_points
    ("emitter.kind=nope", "unknown kind 'nope'; known: ["),
])
def test_bad_overrides_are_refused_by_name(assignment, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        apply_overrides(preset("mmprl", "walker2d", "demo"), [assignment])


def test_a_config_file_changes_any_part_and_can_switch_the_emitter(tmp_path):
    config = preset("mmprl", "walker2d", "demo")
    yaml_file = tmp_path / "change.yaml"
    yaml_file.write_text("emitter:\n  ddpg:\n    batch_size: 64\nloop:\n  log_every: 1\n")
    changed = merge(config, load_file(yaml_file))
    assert changed.emitter.ddpg.batch_size == 64 and changed.loop.log_every == 1
    assert changed.emitter.ddpg.tau == config.emitter.ddpg.tau
    # another kind starts from that kind's defaults
    switched = merge(config, {"emitter": {"kind": "gaussian", "mutation_std": 0.2}})
    assert switched.emitter == GaussianConfig(mutation_std=0.2)
    json_file = tmp_path / "bad.json"
    json_file.write_text("[1, 2]")
    with pytest.raises(ConfigError, match="must hold a mapping"):
        load_file(json_file)
    with pytest.raises(ConfigError, match="does not exist"):
        load_file(tmp_path / "missing.yaml")
    (tmp_path / "c.toml").write_text("")
    with pytest.raises(ConfigError, match="expected .json, .yaml or .yml"):
        load_file(tmp_path / "c.toml")
    with pytest.raises(ConfigError, match="RunConfig: unknown key emiter"):
        merge(config, {"emiter": {}})


@dataclass(frozen=True)
class _UserConfig(EmitterConfig):
    kind: ClassVar[str] = "user_test_kind"
    strength: float = 1.0

    def build(self, run: RunConfig, **options: Any):
        raise NotImplementedError


def test_a_users_emitter_config_is_registered_and_round_trips():
    config = RunConfig("walker2d", _UserConfig(strength=2.5))
    data = config.to_dict()
    assert data["emitter"] == {"kind": "user_test_kind", "strength": 2.5}
    assert RunConfig.from_dict(data) == config
    assert "user_test_kind" in EmitterConfig.registered()
    assert StandaloneDDPGConfig.kind in EmitterConfig.registered()


def test_the_recipe_saves_the_resolved_config_and_refuses_bad_input(tmp_path, capsys):
    out = tmp_path / "run"
    settings = tmp_path / "settings.json"
    settings.write_text(json.dumps({"emitter": {"ddpg": {"batch_size": 16}}}))
    assert main("mmprl", ["--preset", "smoke", *AGENTS_ONLY, "--out", str(out), "--no-progress",
                          "--config", str(settings), "--set", "emitter.ddpg.tau=0.5",
                          "--set", "loop.total_map_updates=4"], domain="walker2d") == 0
    saved = RunConfig.from_dict(json.loads((out / "config.json").read_text()))
    assert saved.emitter.ddpg.batch_size == 16 and saved.emitter.ddpg.tau == 0.5
    assert saved.loop.total_map_updates == 4
    assert json.loads(capsys.readouterr().out)["map_updates"] == 4
    with pytest.raises(SystemExit, match="error: --set 'emitter.ddpg.tua=1'"):
        main("mmprl", ["--preset", "smoke", "--out", str(tmp_path / "x"),
                       "--set", "emitter.ddpg.tua=1"], domain="walker2d")
    with pytest.raises(SystemExit, match="--resume continues the run with its saved"):
        main("mmprl", ["--out", str(out), "--resume", "--set", "seed=2"], domain="walker2d")
    assert not (tmp_path / "x").exists()  # nothing was written for a refused run


def test_fields_that_must_agree_are_set_together():
    config = preset("mmprl", "walker2d", "demo")
    with pytest.raises(ConfigError, match=re.escape("i_init needs one value per agent (4)")):
        apply_overrides(config, ["emitter.num_agents=4"])
    changed = apply_overrides(config, ["emitter.num_agents=4", "emitter.i_init=[1, 1, 2, 2]",
                                       "emitter.ddpg.tau=0.1", "emitter.ddpg.tau=0.2"])
    assert (changed.emitter.num_agents, changed.emitter.i_init) == (4, (1, 1, 2, 2))
    assert changed.emitter.ddpg.tau == 0.2  # the later assignment wins


def test_a_kind_change_takes_the_new_kinds_fields_in_the_same_set():
    config = preset("mmprl", "walker2d", "demo")
    changed = apply_overrides(config, ["emitter.mutation_std=0.3", "emitter.kind=gaussian"])
    assert changed.emitter == GaussianConfig(mutation_std=0.3)
    with pytest.raises(ConfigError, match="emitter has no field 'freq'"):
        apply_overrides(config, ["emitter.kind=gaussian", "emitter.freq=2"])


def test_a_run_can_change_its_network_sizes_and_the_map_records_them(tmp_path):
    from mmprl_rl.qd import QDLoop

    config = apply_overrides(agents_only("walker2d"),
                             ["network.actor_hidden=[16]", "network.critic_hidden=[24, 8]"])
    assert RunConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    loop = QDLoop(config, out_dir=tmp_path / "run", tensorboard=False)
    try:
        loop.step()
        nc = loop.archive.network_config
        assert (nc.actor_hidden, nc.critic_hidden) == ((16,), (24, 8))
        assert nc.critic_obs_units == 48  # not set: the domain's
        elite = next(iter(loop.archive))
        weights = [v for k, v in elite.snapshot["actor"].items(True, True) if "weight" in k[-1]]
        assert weights[0].shape == (16, 17)
    finally:
        loop.emitter.close()
    with pytest.raises(ConfigError, match=r"network.critic_hidden must be sizes >= 1"):
        apply_overrides(config, ["network.critic_hidden=[0]"])


def test_the_library_kinds_register_through_entry_points():
    # a fresh interpreter that imports only the generic layer still reads every library kind
    import subprocess
    import sys

    code = ("import sys; from mmprl_rl.qd import RunConfig, EmitterConfig; "
            "assert 'mmprl_rl.emitters' not in sys.modules; "
            "print(sorted(EmitterConfig.registered())); "
            "print(RunConfig.from_dict({'domain': 'walker2d', 'emitter': {'kind': 'mmprl'}, "
            "'side_emitters': {'kids': {'kind': 'iso_line'}}}).side_emitters['kids'].offspring)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split("\n")
    assert out[0] == "['ddpg', 'gaussian', 'iso_line', 'mmprl']" and out[1] == "16"


def test_config_json_keeps_the_order_of_the_side_emitters(tmp_path):
    # The side emitters' order is the order of a round's candidates: a config.json with
    # them sorted by name would be another run (its restart before the first checkpoint,
    # or a run rebuilt from it, would give another map)
    from mmprl_rl.emitters import IsoLineConfig
    from mmprl_rl.qd import QDLoop
    from mmprl_rl.qd.records import read_config

    base = preset("mmprl", "walker2d", "smoke")
    config = base.replace(
        side_emitters={"wide": IsoLineConfig(offspring=2, iso_sigma=1.0),
                       "narrow": IsoLineConfig(offspring=1)},
        loop=base.loop.replace(total_map_updates=2))
    loop = QDLoop(config, out_dir=tmp_path / "run", tensorboard=False)
    loop.run(progress=False)
    saved = read_config(tmp_path / "run")
    assert list(saved.side_emitters) == ["wide", "narrow"]
    assert saved == config
