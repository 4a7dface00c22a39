"""An agent's numbers do not depend on the agents batched beside it.

The agents' and the evaluations' networks run as one ``baddbmm`` a layer over stacked
weights (mmprl_rl/agents/batched.py). Intel MKL chose kernels by the operands' alignment
and the batch's size, so agent j's actions rounded differently with the number of agents
in its process, and the hexapod with one agent per Ray worker gave another map than the
same run in one process. ``import mmprl_rl`` sets MKL's reproducibility mode
(``MKL_CBWR``) before the first product; these tests fail without it.
"""

from __future__ import annotations

import os

import pytest
import torch

from mmprl_rl.agents.batched import BatchedActor, BatchedCritic, to_compute_layout
from mmprl_rl.emitters import LocalBackend
from mmprl_rl.networks import ActorNet, CriticNet, domain_network
from tests.small_runs import agents_only


def _stacked(nets: list[torch.nn.Module]) -> dict[str, torch.Tensor]:
    """Parameters and buffers of ``nets`` stacked along a leading agent dimension."""
    def entries(net: torch.nn.Module) -> dict[str, torch.Tensor]:
        return {**dict(net.named_parameters()), **dict(net.named_buffers())}

    return to_compute_layout({name: torch.stack([entries(n)[name].detach() for n in nets])
                              for name in entries(nets[0])})


def test_mkl_reproducibility_mode_is_set_by_the_import():
    assert os.environ.get("MKL_CBWR")


@pytest.mark.parametrize("domain", ["walker2d", "hexapod"])
@pytest.mark.parametrize("rows", [1, 3, 16])
def test_each_agents_forward_is_the_same_alone_and_in_any_batch(domain, rows):
    torch.manual_seed(0)
    config = domain_network(domain)
    actors = [ActorNet(config) for _ in range(5)]
    critics = [CriticNet(config) for _ in range(5)]
    actor, critic = BatchedActor.of(actors[0]), BatchedCritic(config)
    obs = torch.randn(5, rows, config.obs_dim)
    act = torch.rand(5, rows, config.action_dim) * 2 - 1
    with torch.no_grad():
        every = actor(_stacked(actors), obs)
        values = critic(_stacked(critics), obs, act)
        for lo, hi in [(4, 5), (3, 5), (2, 5), (0, 4), (1, 4)]:  # alone, pairs, odd, even
            part = actor(_stacked(actors[lo:hi]), obs[lo:hi])
            assert torch.equal(part, every[lo:hi]), (lo, hi)
            assert torch.equal(critic(_stacked(critics[lo:hi]), obs[lo:hi], act[lo:hi]),
                               values[lo:hi]), (lo, hi)


def test_a_hexapod_agent_alone_learns_what_it_learns_beside_another():
    """The recipe's smoke hexapod (2 agents): agent 1 alone, as on its own Ray worker."""
    config = agents_only("hexapod")
    whole, alone = LocalBackend(config), LocalBackend(config, agents=[1])
    try:
        for _ in range(2):
            a, b = whole.run_iteration({}), alone.run_iteration({})
            assert a.performance[1:].tolist() == b.performance.tolist()
            assert (a.snapshots[1:] == b.snapshots).all()
        assert b.train_stats, "the agents trained"
    finally:
        whole.close()
        alone.close()
