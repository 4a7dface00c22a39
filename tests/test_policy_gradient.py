"""Policy-gradient children from a critic shared by the run (PGA-ME's other half)."""

import csv
import re

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from mmprl_rl.cli import describe
from mmprl_rl.emitters import (
    IsoLineConfig,
    PolicyGradientConfig,
    PolicyGradientOffspring,
    policy_gradient_actors,
)
from mmprl_rl.envs import load_domain, make_dm_env
from mmprl_rl.evaluation import evaluate_actors
from mmprl_rl.networks import (
    actor_from_params,
    build_actor,
    build_critic,
    critic_from_params,
    domain_network,
)
from mmprl_rl.presets import preset
from mmprl_rl.qd import QDLoop, RunConfig
from tests.recipes import load_benchmark
from tests.test_map_creation import _archives_equal, whole_twin_and_resumed

WALKER = domain_network("walker2d")


def _stacked(build, n: int, seed: int) -> TensorDict:
    torch.manual_seed(seed)
    return torch.stack([TensorDict.from_module(build(WALKER)).detach().clone()
                        for _ in range(n)])


def _mean_q(critic_params, actor_params, states) -> float:
    actor = actor_from_params(WALKER, actor_params).module
    critic = critic_from_params(WALKER, critic_params).module
    with torch.no_grad():
        return float(critic(states, actor(states)).mean())


def test_policy_gradient_climbs_one_shared_critic_and_each_actor_moves_as_if_alone():
    actors, critic = _stacked(build_actor, 3, 0), _stacked(build_critic, 1, 1)
    g = torch.Generator().manual_seed(2)
    states = torch.randn(512, WALKER.obs_dim, generator=g)
    rows = torch.randint(512, (40, 3, 64), generator=g)
    same = policy_gradient_actors(actors, critic, WALKER, states[rows][:0], lr=1e-2)
    assert (same == actors).all()
    children = policy_gradient_actors(actors, critic, WALKER, states[rows], lr=1e-2)
    for i in range(3):
        before = _mean_q(critic[0], actors[i], states)
        after = _mean_q(critic[0], children[i], states)
        assert after > before + 0.01, (i, before, after)  # up the shared critic's Q
    # actor 1 alone, on its own batches, gets the same actor as in the batch of three
    alone = policy_gradient_actors(actors[1:2], critic, WALKER, states[rows][:, 1:2],
                                   lr=1e-2)
    for key, value in alone[0].items(include_nested=True, leaves_only=True):
        torch.testing.assert_close(value, children[1].get(key), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match=r"observations must be \[steps, 3, B, obs_dim\], "
                                         r"got \[40, 64, 17\]"):
        policy_gradient_actors(actors, critic, WALKER, states[rows][:, 0], lr=1e-2)


def _run_with_gradient(base: RunConfig, *, offspring: int = 2, warmup: int = 100,
                       iso: int = 2, total: int = 40) -> RunConfig:
    critic = PolicyGradientConfig().critic.replace(warmup_steps=warmup, updates_per_block=10,
                                                   batch_size=32, buffer_size=20_000)
    emitter = base.emitter.replace(
        iso_line=IsoLineConfig(offspring=iso),
        policy_gradient=PolicyGradientConfig(offspring=offspring, steps=3,
                                             critic_hidden=(32, 32), critic=critic))
    return base.replace(emitter=emitter, loop=base.loop.replace(total_map_updates=total))


def test_the_shared_critic_learns_the_recorded_episodes_td_error_falls():
    config = _run_with_gradient(preset("mmprl", "walker2d", "smoke"), warmup=0)
    offspring = PolicyGradientOffspring(config, config.emitter.policy_gradient)
    domain = load_domain("walker2d")
    actors = _stacked(build_actor, 4, 3)
    envs = [make_dm_env("walker2d", seed=10 + i) for i in range(4)]
    episodes = evaluate_actors(build_actor(WALKER), actors, envs, domain,
                               transitions=True).transitions
    first = offspring.learn(episodes)
    assert len(offspring.learner.replays[0]) == sum(len(e) for e in episodes)
    for _ in range(30):
        last = offspring.learn([])
    # 300 TD3 updates on these episodes: the TD error falls to under half of the first
    # block's, and the round's children carry the numbers
    assert last["shared_critic_loss"] < 0.5 * first["shared_critic_loss"], (first, last)
    assert offspring.last_stats == last


def test_rounds_add_pg_children_after_warmup_with_their_parents_critics_and_the_greedy(
        tmp_path):
    config = _run_with_gradient(preset("mmprl", "walker2d", "smoke"))
    run = QDLoop(config, out_dir=tmp_path, tensorboard=False)
    gradient = run.emitter.policy_gradient
    proposed: list[tuple[int, TensorDict | None, set[float]]] = []
    propose = gradient.propose

    def record(archive):
        children = propose(archive)
        critics = {float(e.snapshot["critic"]["module", "obs_branch", "weight"][0, 0])
                   for e in archive}
        proposed.append((len(gradient.learner.replays[0]), children, critics))
        return children

    gradient.propose = record
    run.run(progress=False)
    assert "2 policy-gradient children a round (3 Adam steps of lr 0.001 on a shared TD3 " \
           "critic [32, 32], 10 updates of 32 a round after 100 transitions, plus its " \
           "greedy actor)" in describe(config, WALKER, preset="smoke")
    # no children while the buffer holds fewer than 100 transitions, then 2 + the greedy
    assert any(children is None for _, children, _ in proposed)
    for held, children, critics in proposed:
        assert (children is not None) == (held >= 100 and bool(critics))
        if children is not None:
            assert children.batch_size == torch.Size([3])
            for child in children:  # every child carries a critic of the map
                tag = float(child["critic"]["module", "obs_branch", "weight"][0, 0])
                assert tag in critics
    with open(tmp_path / "candidates.csv") as f:
        rows = list(csv.DictReader(f))
    rounds = sorted({int(r["round"]) for r in rows})
    sizes = [sum(int(r["round"]) == k for r in rows) for k in rounds]
    # 2 agents, 2 iso+line children once the map has an elite, 3 more once warm: the
    # policy-gradient children, then the greedy actor
    assert sizes[0] == 2 and set(sizes[1:]) <= {4, 7} and sizes[-1] == 7
    assert [int(r["agent_id"]) for r in rows if int(r["round"]) == rounds[-1]] == [
        0, 1, -1, -1, -2, -2, -3]
    # the greedy actor is the learner's actor of that round, offered last
    last = proposed[-1][1]
    assert not (last["actor"][0] == last["actor"][2]).all()
    assert np.isfinite(run.last_train_stats["shared_critic_loss"])  # logged as train/...


def test_same_seed_same_map_and_resume_is_bit_exact_with_pg_children(tmp_path):
    base = preset("mmprl", "walker2d", "smoke")
    config = _run_with_gradient(base.replace(loop=base.loop.replace(checkpoint_every=3)),
                                total=35)
    whole, resumed = whole_twin_and_resumed(config, tmp_path, checkpoint_after=6, lost=2)
    assert len(whole.emitter.policy_gradient.learner.replays[0]) > 100  # warm by the end
    resumed.run(progress=False)
    _archives_equal(whole.archive, resumed.archive)
    assert resumed.env_steps == whole.env_steps
    a, b = (w.emitter.policy_gradient.learner for w in (whole, resumed))
    for key in ("actor_params", "critic_params", "critic2_params"):
        assert (getattr(a, key) == getattr(b, key)).all()


def test_bad_settings_and_mismatched_checkpoints_say_what_is_wrong():
    with pytest.raises(ValueError, match="policy_gradient.offspring must be >= 0, got -1"):
        PolicyGradientConfig(offspring=-1)
    with pytest.raises(ValueError, match="policy_gradient.lr must be finite and > 0, got 0"):
        PolicyGradientConfig(lr=0)
    with pytest.raises(ValueError, match="policy_gradient.critic.algorithm must be td3"):
        PolicyGradientConfig(critic=PolicyGradientConfig().critic.replace(algorithm="ddpg"))
    with pytest.raises(ValueError, match=r"critic_hidden needs sizes >= 1, got \[256, 0\]"):
        PolicyGradientConfig(critic_hidden=(256, 0))
    config = _run_with_gradient(preset("mmprl", "walker2d", "smoke"))
    plain_config = config.replace(emitter=config.emitter.replace(
        policy_gradient=PolicyGradientConfig()))
    with_pg, plain = config.emitter.build(config), plain_config.emitter.build(plain_config)
    other = config.replace(emitter=config.emitter.replace(
        policy_gradient=config.emitter.policy_gradient.replace(greedy=False)))
    no_greedy = PolicyGradientOffspring(other, other.emitter.policy_gradient)
    try:
        with pytest.raises(ValueError, match="checkpoint has policy-gradient offspring, this "
                                             "run's policy_gradient.offspring is 0"):
            plain.load_state_dict(with_pg.state_dict())
        with pytest.raises(ValueError, match="checkpoint lacks policy-gradient offspring, "
                                             "this run's policy_gradient.offspring is 2"):
            with_pg.load_state_dict(plain.state_dict())
        with pytest.raises(ValueError, match="in 3 simulations, this run in 2 "
                                             r"\(policy_gradient.offspring 2, greedy false\)"):
            no_greedy.load_state_dict(with_pg.policy_gradient.state_dict())
    finally:
        with_pg.close()
        plain.close()


def test_round_benchmark_times_the_driver_with_and_without_pg_children(tmp_path, capsys):
    bench = load_benchmark("bench_policy_gradient_round")
    base = preset("mmprl", "walker2d", "smoke")
    for name, config in (("pg", _run_with_gradient(base, total=30)), ("plain", base)):
        run = QDLoop(config.replace(loop=config.loop.replace(checkpoint_every=100)),
                     out_dir=tmp_path / name, tensorboard=False)
        run.run(progress=False)
        run.emitter.close()
    checkpoint = next((tmp_path / "pg" / "checkpoints").glob("round_*"))
    assert bench.main(["--checkpoint", str(checkpoint), "--rounds", "2"]) == 0
    # the driver makes the 2 iso+line children, then 2 policy-gradient ones and the greedy
    assert re.search(r"with policy-gradient children \(5 candidates\), [\d.]+ s without "
                     r"\(2\): [\d.]+ times", capsys.readouterr().out)
    plain = next((tmp_path / "plain" / "checkpoints").glob("round_*"))
    with pytest.raises(SystemExit):
        bench.main(["--checkpoint", str(plain)])
    assert "the run has no policy-gradient children" in capsys.readouterr().err
