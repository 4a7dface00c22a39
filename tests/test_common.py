"""Scenario registry, descriptor spaces and the paper's networks."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from domains.common import DescriptorSpace, Scenario, ScenarioRegistry, UnknownScenarioError
from mmprl_rl.networks import NETWORK_PRESETS, NetworkConfig, build_actor, build_critic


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
    walker = NETWORK_PRESETS["walker2d"]
    n_actor = sum(p.numel() for p in build_actor(walker).parameters())
    assert n_actor == 3306  # the paper: "The policies contain 3306 parameters"
    hexa = NETWORK_PRESETS["hexapod"]
    total = sum(p.numel() for m in (build_actor(hexa), build_critic(hexa))
                for p in m.parameters())
    assert 0.45e6 < total < 0.55e6
    assert NetworkConfig.from_dict(hexa.to_dict()) == hexa


def test_actor_respects_action_bounds_and_critic_is_unbounded():
    cfg = NETWORK_PRESETS["hexapod"]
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
