"""Scenario registry, model edits, descriptor spaces, the domain contract and the paper's
networks."""

import dataclasses
import functools
import subprocess
import sys
import types

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from domains import hexapod, walker2d
from domains.common import (
    MEMBERS,
    NETWORK_FIELDS,
    DescriptorSpace,
    Domain,
    MjcfEdit,
    Scenario,
    ScenarioRegistry,
    UnknownScenarioError,
    cacheable_edit,
    contract_problems,
)
from mmprl_rl.networks import NetworkConfig, build_actor, build_critic, domain_network


def _registry() -> ScenarioRegistry:
    reg = ScenarioRegistry("toy", default_set=("N", "L1"))
    reg.register("normal", r"N", lambda m: Scenario("N", "normal"), usage="N")

    def limited(m):
        j = int(m.group(1))
        if j > 5:
            raise ValueError(f"joint {j} out of range 0..5")
        return Scenario(f"L{j}", "limited", {"joint": j})

    reg.register("limited", r"L(\d+)", limited, usage="L<j>, j in 0..5")
    return reg


def test_registry_parses_and_lists_forms():
    reg = _registry()
    assert reg.parse("L3").params == {"joint": 3}
    assert reg("N").kind == "normal"
    assert reg.default_set == ("N", "L1")
    with pytest.raises(UnknownScenarioError, match=r"'X9'.*N; L<j>, j in 0..5"):
        reg.parse("X9")
    with pytest.raises(UnknownScenarioError, match="joint 7 out of range"):
        reg.parse("L7")
    with pytest.raises(UnknownScenarioError, match="must be a str"):
        reg.parse(3)
    with pytest.raises(ValueError, match="already registered"):
        reg.register("normal", r"M", lambda m: Scenario("M", "m"), usage="M")


def test_descriptor_space_nearest_value_quantisation():
    space = DescriptorSpace.uniform("stance", 1, low=[0.0] * 2, high=[1.0] * 2, bins=5)
    assert space.grid_shape == (5, 5)
    idx = space.index([[0.0, 0.124], [0.126, 0.5], [0.875, 1.3], [-0.2, 0.3749]])
    np.testing.assert_array_equal(idx, [[0, 0], [1, 2], [4, 4], [0, 1]])
    np.testing.assert_allclose(space.value(idx[1]), [0.25, 0.5])
    assert DescriptorSpace.from_dict(space.to_dict()) == space
    with pytest.raises(ValueError, match="size 2"):
        space.index([0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="non-finite"):
        space.index([np.nan, 0.1])
    with pytest.raises(ValueError, match="high > low"):
        DescriptorSpace.uniform("bad", 1, low=[1.0], high=[1.0])


def test_paper_network_sizes():
    walker = domain_network("walker2d")
    n_actor = sum(p.numel() for p in build_actor(walker).parameters())
    assert n_actor == 3306  # the paper: "The policies contain 3306 parameters"
    hexa = domain_network("hexapod")
    total = sum(p.numel() for m in (build_actor(hexa), build_critic(hexa))
                for p in m.parameters())
    assert 0.45e6 < total < 0.55e6
    assert NetworkConfig.from_dict(hexa.to_dict()) == hexa


def test_actor_respects_action_bounds_and_critic_is_unbounded():
    cfg = domain_network("hexapod")
    torch.manual_seed(0)
    actor, critic = build_actor(cfg), build_critic(cfg)
    td = TensorDict({"observation": 100 * torch.randn(64, cfg.obs_dim)}, [64])
    actor(td)
    assert td["action"].abs().max() <= 0.785 + 1e-6
    assert td["action"].abs().max() > 0.7  # saturates near the bound with huge inputs
    with torch.no_grad():
        for p in critic.parameters():
            p.fill_(1.0)
    critic(td)
    assert td["state_action_value"].shape == (64, 1)
    assert td["state_action_value"].abs().max() > 1.0  # no tanh on the critic output


def test_registry_contains_and_unregister():
    reg = _registry()
    assert "limited" in reg and "slope" not in reg
    reg.unregister("limited")
    assert "limited" not in reg
    with pytest.raises(UnknownScenarioError):
        reg.parse("L1")
    with pytest.raises(KeyError, match="no scenario form 'limited'"):
        reg.unregister("limited")


def test_import_plugin_by_path_and_bad_values(tmp_path):
    from mmprl_rl.plugins import import_plugin

    plugin = tmp_path / "my_plugin.py"
    plugin.write_text("VALUE = 42\n")
    assert import_plugin(str(plugin)).VALUE == 42
    assert import_plugin("json").dumps([1]) == "[1]"
    with pytest.raises(ValueError, match="'missing.py' does not exist"):
        import_plugin("missing.py")
    with pytest.raises(ValueError, match="cannot import plugin module 'no_such_mod_xyz'"):
        import_plugin("no_such_mod_xyz")


# --- the domain contract -----------------------------------------------------------------
def test_contract_members_and_network_fields_match_the_library():
    assert MEMBERS == ("SUITE", "SCENARIOS", "DESCRIPTOR_SPACE", "EPISODE_STEPS", "NETWORK",
                       "load", "raw_descriptor")
    assert NETWORK_FIELDS == tuple(f.name for f in dataclasses.fields(NetworkConfig))
    for module in (walker2d, hexapod):
        assert isinstance(module, Domain) and contract_problems(module) == []
        assert dataclasses.asdict(NetworkConfig(**module.NETWORK)) == module.NETWORK
        assert type(module.NETWORK) is dict
    assert not isinstance(object(), Domain)
    assert contract_problems(object()) == ["missing " + ", ".join(MEMBERS)]
    assert callable(walker2d.batched_task) and callable(hexapod.batched_task)


def test_an_optional_batched_task_must_be_callable():
    fake = types.SimpleNamespace(**{name: getattr(walker2d, name) for name in MEMBERS})
    assert contract_problems(fake) == []  # batched_task is optional
    fake.batched_task = "domains.walker2d.batched"
    assert contract_problems(fake) == ["batched_task is str, not callable (it is optional: "
                                       "docs/domains.md)"]


def test_network_sizes_are_the_papers():
    assert walker2d.NETWORK == {"obs_dim": 17, "action_dim": 6, "action_low": -1.0,
                                "action_high": 1.0, "actor_hidden": (40, 40, 20),
                                "critic_obs_units": 48, "critic_action_units": 16,
                                "critic_hidden": (64, 32)}
    assert hexapod.NETWORK == {"obs_dim": 41, "action_dim": 18, "action_low": -0.785,
                               "action_high": 0.785, "actor_hidden": (400, 400, 200),
                               "critic_obs_units": 300, "critic_action_units": 100,
                               "critic_hidden": (400, 200)}


def test_domains_do_not_import_the_library():
    code = ("import sys, domains.walker2d, domains.hexapod, domains.common; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'mmprl_rl'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"


# --- model edits -------------------------------------------------------------------------
def _edit(root, *, size, names=()):
    root.append((size, names))


def test_mjcf_edit_calls_its_function_and_is_equal_by_value():
    edit = MjcfEdit.of(_edit, size=0.1, names=("a",))
    tree = []
    edit(tree)
    assert tree == [(0.1, ("a",))]
    assert edit == MjcfEdit.of(_edit, names=("a",), size=0.1)  # keyword order is irrelevant
    assert hash(edit) == hash(MjcfEdit.of(_edit, names=("a",), size=0.1))
    assert edit != MjcfEdit.of(_edit, size=0.2, names=("a",))
    assert cacheable_edit(None) and cacheable_edit(edit)
    assert not cacheable_edit(MjcfEdit.of(_edit, size=0.1, names=["a"]))  # a list: no hash
    assert not cacheable_edit(functools.partial(_edit, size=0.1))
    assert not cacheable_edit(lambda root: None)
