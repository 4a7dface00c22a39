"""The EmitterGroup's contract beyond iso+line children: the offspring episodes an
observing emitter hears, and the error lines of a group that cannot run."""

from typing import Any, ClassVar

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from mmprl_rl.emitters import IsoLineConfig
from mmprl_rl.networks import build_actor, build_critic, run_network
from mmprl_rl.qd import EmitterConfig, EmitterGroup, Offspring, OffspringEmitter, QDLoop
from tests.small_runs import agents_only


class FixedConfig(EmitterConfig):
    kind: ClassVar[str] = "fixed_test"

    def make(self, run, *, stream: str, **options: Any) -> "FixedPolicies":
        return FixedPolicies(run)


class FixedPolicies(OffspringEmitter):
    """Proposes ``n`` random policies a round, and records what it hears."""

    observes_episodes = True

    def __init__(self, run, n: int = 3, simulations: int = 3) -> None:
        self.network_config = run_network(run)
        self.simulations = simulations
        self.n = n
        self.heard: list[list[TensorDict]] = []
        torch.manual_seed(0)
        self.policies = torch.stack([TensorDict({
            "actor": TensorDict.from_module(build_actor(self.network_config)).detach().clone(),
            "critic": TensorDict.from_module(build_critic(self.network_config)).detach().clone(),
        }) for _ in range(n)])

    def propose(self, archive):
        return Offspring(self.policies, iteration=1, from_map=0)

    def observe_episodes(self, episodes):
        self.heard.append(episodes)


def test_an_observing_emitter_hears_every_offspring_episode_of_the_round(tmp_path):
    config = agents_only("walker2d")
    run = QDLoop(config, out_dir=tmp_path, tensorboard=False)
    fixed = FixedPolicies(config)
    group = EmitterGroup(config, {"mmprl": run.emitter, "fixed": fixed})
    try:
        candidates = group.ask(run.archive, max_candidates=10)
        # the agents' 2 candidates, then the 3 policies (none drawn from the map)
        assert candidates.agent_id.tolist() == [0, 1, -1, -1, -1]
        assert candidates.from_map == 0
        (episodes,) = fixed.heard
        assert len(episodes) == 3
        for episode, ret in zip(episodes, candidates.episode_return[2:], strict=True):
            assert episode["next", "done"][-1].item() and not episode["next", "done"][:-1].any()
            np.testing.assert_allclose(float(episode["next", "reward"].sum()), ret, rtol=1e-5)
            assert episode["observation"].shape[-1] == episode["next", "observation"].shape[-1]
        assert candidates.env_steps > sum(len(e) for e in episodes)  # the agents' too
    finally:
        group.close()


def test_a_group_refuses_more_offspring_than_simulations_and_a_foreign_state(tmp_path):
    config = agents_only("walker2d")
    run = QDLoop(config, out_dir=tmp_path, tensorboard=False)
    group = EmitterGroup(config, {"mmprl": run.emitter,
                                  "fixed": FixedPolicies(config, n=3, simulations=2)})
    try:
        with pytest.raises(ValueError, match="emitter 'fixed' proposed 3 policies of 1 "
                                             "episodes, but declared 2 simulations"):
            group.ask(run.archive, max_candidates=10)
        state = group.state_dict()
        state["simulations"] = {"other": state["simulations"]["fixed"]}
        with pytest.raises(ValueError, match=r"checkpoint evaluates offspring of \['other'\], "
                                             r"this run of \['fixed'\]"):
            group.load_state_dict(state)
    finally:
        group.close()
    with pytest.raises(ValueError, match="EmitterGroup needs at least one emitter"):
        EmitterGroup(config, {})


def test_a_registered_kind_runs_as_a_side_emitter_under_its_name(tmp_path):
    config = agents_only("walker2d").replace(
        side_emitters={"fixed": FixedConfig(), "iso_line": IsoLineConfig(offspring=2)})
    config = config.replace(loop=config.loop.replace(total_map_updates=9, checkpoint_every=0))
    run = QDLoop(config, out_dir=tmp_path, tensorboard=False)
    run.run(progress=False)
    # round 1: 2 agents and the 3 fixed policies (the children need a map); round 2: all
    assert run.map_updates == 2 + 3 + 2 + 3 + 2
    assert list(run.emitter.emitters) == ["mmprl", "fixed", "iso_line"]
