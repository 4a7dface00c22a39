"""TD3 in the batched learner (``DDPGConfig(algorithm="td3")``, Fujimoto et al. 2018).

Checked: the TD3 target against a hand computation on the real modules, the delayed actor
and target updates, one update block against TorchRL's ``TD3Loss`` learner fed the same
batches and noise, size independence, checkpoints and per-agent regrouping, elites (Q2
kept), divergence restore of the second critic, and learning on the point-mass task.
"""

from __future__ import annotations

import io

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.objectives import SoftUpdate, TD3Loss, ValueEstimators

from mmprl_rl.agents import DDPGConfig, DDPGEnsemble
from mmprl_rl.agents.batched import td3_target
from mmprl_rl.agents.common import agent_seeds
from mmprl_rl.agents.ensemble import join_state_dicts, split_state_dict
from mmprl_rl.agents.noise import NoiseSchedule
from mmprl_rl.networks import NetworkConfig, build_actor, build_critic
from tests.test_agents import (
    POINT_NETS,
    WALKER,
    assert_td_equal,
    collect_and_train,
    max_abs_diff,
    transitions,
)

torch.set_num_threads(1)

# action range [-2, 2]: the smoothing noise is in half-widths, so it is scaled by 2 here
WIDE = NetworkConfig(obs_dim=3, action_dim=2, actor_hidden=(8, 8), critic_obs_units=8,
                     critic_action_units=4, critic_hidden=(8,), action_low=-2.0,
                     action_high=2.0)


def td3_config(**changes: object) -> DDPGConfig:
    base = dict(batch_size=4, updates_per_block=12, buffer_size=500, lr_actor=1e-3,
                lr_critic=1e-3, algorithm="td3", target_update="update")
    base.update(changes)
    return DDPGConfig(**base)


def fed(cfg: DDPGConfig, nc: NetworkConfig, n: int, *, seed: int) -> DDPGEnsemble:
    """An ensemble whose agents each hold 60 transitions of their own."""
    ens = DDPGEnsemble(cfg, nc, n, seed=seed)
    ens.observe(torch.stack([transitions([30, 30], obs_dim=nc.obs_dim,
                                         action_dim=nc.action_dim, seed=seed + i)
                             for i in range(n)]))
    return ens


def nets_of(ens: DDPGEnsemble, i: int) -> dict[str, TensorDict]:
    return {name: td[i].detach().clone() for name, td in ens._networks.items()}


def test_config_td3_settings_and_validation() -> None:
    cfg = DDPGConfig()
    assert (cfg.algorithm, cfg.policy_delay, cfg.target_noise, cfg.target_noise_clip) == (
        "ddpg", 2, 0.2, 0.5)
    assert DDPGConfig.from_dict(td3_config().to_dict()) == td3_config()
    for changes, match in (({"algorithm": "sac"}, "algorithm"),
                           ({"policy_delay": 0}, "policy_delay"),
                           ({"target_noise": -0.1}, "target_noise must"),
                           ({"target_noise_clip": -1.0}, "target_noise_clip must")):
        with pytest.raises(ValueError, match=match):
            DDPGConfig(**changes)


def test_td3_target_is_the_min_of_twins_at_the_smoothed_target_action() -> None:
    n, B = 2, 64
    cfg = td3_config(batch_size=B, target_noise=0.4, target_noise_clip=0.5)
    ens = DDPGEnsemble(cfg, WIDE, n, seed=3)
    assert not torch.equal(ens.critic_params["module", "head", "1", "weight"],
                           ens.critic2_params["module", "head", "1", "weight"])
    with torch.no_grad():  # targets that differ from the online networks (seeded)
        perturb = torch.Generator().manual_seed(11)
        for name in ("target_actor", "target_critic", "target_critic2"):
            ens._networks[name].apply_(
                lambda x: x + 0.3 * torch.randn(x.shape, generator=perturb))
    # the smoothing noise: the agent's own generator, one [B, a] normal per update, times
    # 0.4 half-widths (0.8), clipped at 0.5 half-widths (1.0)
    noise = ens._smoothing_noise(3)
    for i in range(n):
        g = torch.Generator().manual_seed(agent_seeds(3 + i)["target_noise"])
        z = torch.stack([torch.randn(B, 2, generator=g) for _ in range(3)])
        assert torch.equal(noise[:, i], (z * 0.8).clamp(-1.0, 1.0))
    assert float(noise.abs().max()) == 1.0 and bool((noise.abs() == 1.0).any())
    g = torch.Generator().manual_seed(0)
    next_obs = 10 * torch.randn(n, B, 3, generator=g)  # actions near the bounds
    reward = torch.randn(n, B, 1, generator=g)
    terminated = torch.rand(n, B, 1, generator=g) < 0.3
    eps = noise[0]
    y = td3_target(ens.batched_actor, ens.batched_critic, ens._target_actor_compute,
                   ens._target_critics, next_obs=next_obs, reward=reward,
                   terminated=terminated, gamma=0.9, smoothing_noise=eps, action_low=-2.0,
                   action_high=2.0)
    for i in range(n):
        actor, q1, q2 = build_actor(WIDE), build_critic(WIDE), build_critic(WIDE)
        with torch.no_grad():
            TensorDict.from_module(actor).update_(ens.target_actor_params[i])
            TensorDict.from_module(q1).update_(ens.target_critic_params[i])
            TensorDict.from_module(q2).update_(ens.target_critic2_params[i])
            td = actor(TensorDict({"observation": next_obs[i]}, [B]))
            raw = td["action"] + eps[i]
            assert bool((raw.abs() > 2).any())  # the clip to the action range matters
            td["action"] = raw.clamp(-2.0, 2.0)
            v1 = q1(td.clone())["state_action_value"].squeeze(-1)
            v2 = q2(td.clone())["state_action_value"].squeeze(-1)
        assert bool((v1 < v2).any()) and bool((v2 < v1).any())  # the min picks from both
        expected = (reward[i].squeeze(-1)
                    + 0.9 * (~terminated[i].squeeze(-1)).float() * torch.minimum(v1, v2))
        assert torch.allclose(y[i], expected, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("delay", [2, 3])
def test_actor_and_targets_change_only_on_delayed_updates(delay: int) -> None:
    ens = fed(td3_config(updates_per_block=1, policy_delay=delay), WIDE, 2, seed=1)
    for update in range(1, 2 * delay + 1):
        before = nets_of(ens, 1)
        ens.train_block()
        after = nets_of(ens, 1)
        delayed = update % delay == 0
        for name in ("critic", "critic2"):
            assert max_abs_diff(before[name], after[name]) > 0, (update, name)
        for name in ("actor", "target_actor", "target_critic", "target_critic2"):
            assert (max_abs_diff(before[name], after[name]) > 0) == delayed, (update, name)
        if delayed:  # Polyak averaging towards the online networks just updated
            for name in ("actor", "critic", "critic2"):
                expected = before["target_" + name].apply(
                    lambda t, p: t.lerp(p, 0.01), after[name])
                assert max_abs_diff(expected, after["target_" + name]) < 1e-7
    steps = {float(s["step"]) for s in ens.adam.optimizer.state.values()}
    actor_steps = {float(s["step"]) for s in ens.actor_adam.optimizer.state.values()}
    assert steps == {2.0 * delay} and actor_steps == {2.0}


def test_block_target_update_is_one_soft_update_after_the_block() -> None:
    ens = fed(td3_config(updates_per_block=5, target_update="block"), WIDE, 1, seed=2)
    before = nets_of(ens, 0)
    stats = ens.train_block()
    after = nets_of(ens, 0)
    for name in ("actor", "critic", "critic2"):
        expected = before["target_" + name].apply(lambda t, p: t.lerp(p, 0.01), after[name])
        assert max_abs_diff(expected, after["target_" + name]) < 1e-7
    assert {float(s["step"]) for s in ens.actor_adam.optimizer.state.values()} == {2.0}
    assert stats["updates"] == 5 and stats["loss_value"].shape == (1,)
    # a block shorter than the delay: no actor step, its loss still reported (finite)
    short = fed(td3_config(updates_per_block=1, policy_delay=2), WIDE, 1, seed=2)
    stats = short.train_block()
    assert not any(short.actor_adam.optimizer.state.values())
    assert bool(torch.isfinite(stats["loss_actor"]))
    assert stats["agents_restored"] == 0


def _torchrl_td3(ens: DDPGEnsemble, i: int, cfg: DDPGConfig
                 ) -> tuple[TD3Loss, SoftUpdate, torch.optim.Adam, torch.optim.Adam]:
    """Agent ``i`` of ``ens`` as TorchRL's TD3Loss, SoftUpdate and two Adams."""
    nc = ens.network_config
    actor, critic = build_actor(nc), build_critic(nc)
    half = (nc.action_high - nc.action_low) / 2
    loss = TD3Loss(actor, critic, action_spec=Bounded(nc.action_low, nc.action_high,
                                                      shape=(nc.action_dim,)),
                   num_qvalue_nets=2, policy_noise=cfg.target_noise * half,
                   noise_clip=cfg.target_noise_clip * half, loss_function="l2")
    loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.gamma)
    with torch.no_grad():
        loss.actor_network_params.update_(ens.actor_params[i])
        loss.qvalue_network_params[0].update_(ens.critic_params[i])
        loss.qvalue_network_params[1].update_(ens.critic2_params[i])
        loss.target_actor_network_params.update_(ens.target_actor_params[i])
        loss.target_qvalue_network_params[0].update_(ens.target_critic_params[i])
        loss.target_qvalue_network_params[1].update_(ens.target_critic2_params[i])
    critic_opt = torch.optim.Adam(loss.qvalue_network_params.values(True, True),
                                  lr=cfg.lr_critic, fused=True)
    actor_opt = torch.optim.Adam(loss.actor_network_params.values(True, True),
                                 lr=cfg.lr_actor, fused=True)
    return loss, SoftUpdate(loss, tau=cfg.tau), critic_opt, actor_opt


@pytest.mark.parametrize("target_noise", [0.2, 0.0])
def test_update_block_equals_torchrl_td3_loss_learner(target_noise: float) -> None:
    """A block of 4 updates (actor on the 2nd and 4th) equals TorchRL's TD3 per agent.

    The reference is TorchRL's TD3 training loop (critic step on ``value_loss``; every
    ``policy_delay``-th update an actor step on ``actor_loss`` and a ``SoftUpdate``) on
    the batches the ensemble drew, its global RNG set to the agent's target noise
    generator so that ``TD3Loss`` draws the same smoothing noise.
    """
    n = 2
    cfg = td3_config(updates_per_block=4, batch_size=16, target_noise=target_noise,
                     tau=0.05)
    ens = fed(cfg, WALKER, n, seed=11)
    refs = [_torchrl_td3(ens, i, cfg) for i in range(n)]
    sampled = []
    sample_block = ens._sample_block
    ens._sample_block = lambda: sampled.append(sample_block()) or sampled[-1]
    stats = ens.train_block()
    batch = sampled[0]
    for i, (loss, updater, critic_opt, actor_opt) in enumerate(refs):
        losses = []
        with torch.random.fork_rng(devices=[]):
            torch.set_rng_state(torch.Generator().manual_seed(
                agent_seeds(11 + i)["target_noise"]).get_state())
            for u in range(4):
                td = TensorDict({
                    "observation": batch["observation"][u, i],
                    "action": batch["action"][u, i],
                    ("next", "observation"): batch["next_observation"][u, i],
                    ("next", "reward"): batch["next_reward"][u, i],
                    ("next", "done"): batch["next_done"][u, i],
                    ("next", "terminated"): batch["next_terminated"][u, i]}, [16])
                value_loss = loss.value_loss(td)[0]
                critic_opt.zero_grad()
                value_loss.backward()
                critic_opt.step()
                losses.append(float(value_loss))
                if (u + 1) % 2 == 0:
                    actor_loss = loss.actor_loss(td)[0]
                    actor_opt.zero_grad()
                    actor_loss.backward()
                    actor_opt.step()
                    updater.step()
        assert float(stats["loss_value"][i]) == pytest.approx(sum(losses) / 4, rel=1e-4)
        for mine, theirs in (
                (ens.actor_params[i], loss.actor_network_params),
                (ens.critic_params[i], loss.qvalue_network_params[0]),
                (ens.critic2_params[i], loss.qvalue_network_params[1]),
                (ens.target_actor_params[i], loss.target_actor_network_params),
                (ens.target_critic_params[i], loss.target_qvalue_network_params[0]),
                (ens.target_critic2_params[i], loss.target_qvalue_network_params[1])):
            assert max_abs_diff(mine.detach(), theirs.data) < 1e-5


def test_ensemble_agents_do_not_depend_on_the_ensemble_size() -> None:
    cfg = td3_config(updates_per_block=5, batch_size=8)
    whole = fed(cfg, WALKER, 3, seed=5)
    singles = []
    for i in range(3):
        single = DDPGEnsemble(cfg, WALKER, 1, seed=5 + i)
        single.observe(transitions([30, 30], obs_dim=17, action_dim=6, seed=5 + i), agent=0)
        singles.append(single)
    for _ in range(3):
        whole.train_block()
        for single in singles:
            single.train_block()
    for i, single in enumerate(singles):
        for name, td in whole._networks.items():
            assert_td_equal(td[i], single._networks[name][0])


def _train_and_compare(a: DDPGEnsemble, b: DDPGEnsemble, blocks: int = 2) -> None:
    for _ in range(blocks):
        sa, sb = a.train_block(), b.train_block()
        assert torch.equal(sa["loss_value"], sb["loss_value"])
    for name, td in a._networks.items():
        assert_td_equal(td, b._networks[name])
    obs = torch.randn(a.num_agents, 17)
    assert torch.equal(a.act(obs, explore=True), b.act(obs, explore=True))


def test_state_dict_round_trip_continues_bit_exactly() -> None:
    cfg = td3_config(updates_per_block=3, batch_size=8)
    ens = fed(cfg, WALKER, 2, seed=3)
    ens.train_block()
    buf = io.BytesIO()
    torch.save(ens.state_dict(include_replay=True), buf)
    buf.seek(0)
    clone = DDPGEnsemble(cfg, WALKER, 2, seed=50)
    clone.load_state_dict(torch.load(buf, weights_only=False))
    # 3 updates so far: the next block's actor steps fall on other updates than a fresh
    # ensemble's, and the target noise generators must continue, not restart
    _train_and_compare(ens, clone)
    with pytest.raises(ValueError, match="checkpoint is of TD3 agents"):
        DDPGEnsemble(cfg.replace(algorithm="ddpg"), WALKER, 2).load_state_dict(
            ens.state_dict())
    with pytest.raises(ValueError, match="checkpoint is of DDPG agents"):
        clone.load_state_dict(DDPGEnsemble(cfg.replace(algorithm="ddpg"), WALKER,
                                           2).state_dict())


def test_split_and_join_regroup_agents_bit_exactly() -> None:
    cfg = td3_config(updates_per_block=3, batch_size=8)
    whole = fed(cfg, WALKER, 3, seed=7)
    whole.train_block()
    rows = split_state_dict(whole.state_dict(include_replay=True))
    assert {"critic2", "target_critic2", "actor_optimizer", "target_noise_rng"} <= set(rows[0])
    first = DDPGEnsemble(cfg, WALKER, 1, seed=7)
    rest = DDPGEnsemble(cfg, WALKER, 2, seed=8)
    first.load_state_dict(join_state_dicts(first.state_dict(), rows[:1]))
    rest.load_state_dict(join_state_dicts(rest.state_dict(), rows[1:]))
    for _ in range(2):
        whole.train_block()
        first.train_block()
        rest.train_block()
    for name, td in whole._networks.items():
        assert_td_equal(td[0], first._networks[name][0])
        assert_td_equal(td[1:], rest._networks[name])


def test_load_snapshot_loads_actor_and_q1_and_keeps_q2() -> None:
    cfg = td3_config(updates_per_block=4)
    ens = fed(cfg, WALKER, 2, seed=1)
    ens.train_block()
    elite = fed(cfg, WALKER, 1, seed=40).snapshot(0)
    assert set(elite.keys()) == {"actor", "critic"}
    assert_td_equal(ens.snapshot(1)["critic"], ens.critic_params[1].detach())
    before = nets_of(ens, 1)
    other = nets_of(ens, 0)
    assert ens.load_snapshot(1, elite)
    after = nets_of(ens, 1)
    for name in ("actor", "critic"):
        assert_td_equal(after[name], elite[name])
        assert_td_equal(after["target_" + name], elite[name])
    for name in ("critic2", "target_critic2"):
        assert_td_equal(after[name], before[name])
    for name, td in nets_of(ens, 0).items():
        assert_td_equal(td, other[name])


def test_divergence_of_the_second_critic_restores_the_agent() -> None:
    cfg = td3_config(updates_per_block=4)
    ens = fed(cfg, WALKER, 2, seed=1)
    ens.train_block()
    good = [nets_of(ens, i) for i in range(2)]
    healthy = fed(cfg, WALKER, 2, seed=1)
    healthy.train_block()
    with torch.no_grad():
        ens.critic2_params[1]["module", "head", "1", "bias"].fill_(float("inf"))
    stats = ens.train_block()
    # the infinite Q2 makes agent 1's block non-finite; it is put back to its state at the
    # start of the block (the infinite value itself came before the block, so the start
    # state is not finite either: the agent is re-initialised from its seed)
    assert stats["agents_restored"] == 1
    fresh = DDPGEnsemble(cfg, WALKER, 2, seed=1)
    for name, td in nets_of(ens, 1).items():
        assert_td_equal(td, fresh._networks[name][1].detach())
    # agent 0 is untouched by its neighbour's divergence
    healthy.train_block()
    for name, td in nets_of(ens, 0).items():
        assert_td_equal(td, healthy._networks[name][0].detach())
    assert max_abs_diff(nets_of(ens, 0)["critic2"], good[0]["critic2"]) > 0
    # a Q2 that diverges during a block from a finite start: back to the block's start
    start = [nets_of(ens, i) for i in range(2)]
    critic_step = ens.adam.step

    def diverging_step(grads: list[torch.Tensor]) -> None:
        critic_step(grads)
        with torch.no_grad():
            ens._critic2_compute["head.1.bias"][1].fill_(float("nan"))

    ens.adam.step = diverging_step
    stats = ens.train_block()
    assert stats["agents_restored"] == 1
    for name, td in nets_of(ens, 1).items():
        assert_td_equal(td, start[1][name])
    assert max_abs_diff(nets_of(ens, 0)["critic2"], start[0]["critic2"]) > 0


def _greedy_return(ens: DDPGEnsemble) -> torch.Tensor:
    """Noise-free 25-step return of each agent on the point mass, mean over 21 starts."""
    x = torch.linspace(-1, 1, 21).reshape(1, 21, 1).expand(ens.num_agents, 21, 1)
    total = torch.zeros(ens.num_agents, 21)
    for _ in range(25):
        x = (x + 0.2 * ens.act(x, explore=False).clamp(-1, 1)).clamp(-2, 2)
        total -= x.squeeze(-1) ** 2
    return total.mean(-1)


def test_td3_learns_point_mass_through_a_collector() -> None:
    """The noise-free return on the 25-step point mass rises from -11..-27 to near 0.

    With this budget (1500 steps, 750 updates per agent), ensemble seeds 0, 2, 4 gave
    untrained returns between -27 and -11 and trained ones between -1.9 and -0.35 (the
    same task and budget as the DDPG learning test in tests/test_agents.py).
    """
    cfg = DDPGConfig(lr_actor=3e-3, lr_critic=3e-3, tau=0.02, batch_size=32,
                     updates_per_block=50, buffer_size=10_000, target_update="update",
                     noise=NoiseSchedule(((None, 0.1),)), algorithm="td3")
    ens = DDPGEnsemble(cfg, POINT_NETS, 2, seed=2)
    untrained = _greedy_return(ens)
    collect_and_train(ens, frames_per_agent=1500, frames_per_batch=100)
    trained = _greedy_return(ens)
    # stated margin: at least 8 return units better than untrained, and above -2.5
    assert bool((trained > untrained + 8.0).all()), (untrained, trained)
    assert bool((trained > -2.5).all()), (untrained, trained)
    assert ens.updates == 15 * 50
