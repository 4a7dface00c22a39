"""Tests of mmprl_rl.agents: the sampler guarantee, the noise schedule, the batched DDPG
learner against TorchRL's DDPGLoss, elite switches and bit-exact checkpoints (paper
Sec. III-C, IV-D)."""

from __future__ import annotations

import io
import logging
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Bounded, Composite, LazyTensorStorage, ReplayBuffer, Unbounded
from torchrl.envs import EnvBase, StepCounter, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import DDPGLoss, ValueEstimators

from mmprl_rl.agents import (
    DDPG_PRESETS,
    DDPGConfig,
    DDPGEnsemble,
    NewestEpisodeSampler,
    NoiseSchedule,
    ScheduledGaussianNoise,
    ddpg_preset,
    forced_counts,
    per_agent_adam,
)
from mmprl_rl.agents.batched import ddpg_losses, td0_target
from mmprl_rl.agents.numerics import flush_denormal, flush_denormal_is_on
from mmprl_rl.agents.per_agent_adam import PerAgentAdam, fused_kernel_available
from mmprl_rl.agents.replay import extend_quietly
from mmprl_rl.networks import NetworkConfig, build_actor, build_critic, domain_network
from tests.reference_ddpg import DDPGAgent, train_ddpg

torch.set_num_threads(1)

WALKER = domain_network("walker2d")
SMALL = NetworkConfig(obs_dim=3, action_dim=2, actor_hidden=(8, 8), critic_obs_units=8,
                      critic_action_units=4, critic_hidden=(8,))

# -- helpers ---------------------------------------------------------------------------
def transitions(lengths: list[int], *, obs_dim: int = 1, action_dim: int = 1, start: int = 0,
                last_open: bool = False, seed: int = 0) -> TensorDict:
    """Episodes of the given lengths, back to back; ``w`` numbers the transitions."""
    g = torch.Generator().manual_seed(seed)
    total = sum(lengths)
    done = torch.zeros(total, 1, dtype=torch.bool)
    ends = torch.tensor(lengths).cumsum(0) - 1
    done[ends] = True
    if last_open:
        done[-1] = False
    return TensorDict({
        "w": torch.arange(start, start + total),
        "observation": torch.randn(total, obs_dim, generator=g),
        "action": torch.rand(total, action_dim, generator=g) * 2 - 1,
        ("next", "observation"): torch.randn(total, obs_dim, generator=g),
        ("next", "reward"): torch.randn(total, 1, generator=g),
        ("next", "done"): done,
        ("next", "terminated"): done.clone(),
    }, [total])


def buffer(capacity: int, fraction: float = 0.05, batch_size: int | None = None, *,
           newest: str = "completed", seed: int = 0) -> ReplayBuffer:
    return ReplayBuffer(storage=LazyTensorStorage(capacity),
                        sampler=NewestEpisodeSampler(fraction, batch_size=batch_size,
                                                     newest=newest),
                        generator=torch.Generator().manual_seed(seed))


class PointMass1D(EnvBase):
    """x' = clip(x + 0.2 a, -2, 2), reward -x'^2, x0 ~ U(-1, 1); the optimum drives x to 0.

    ``num_envs=None``: one env (batch size ``[]``); ``n``: n of them (batch size ``[n]``,
    one per agent of an ensemble).
    """

    def __init__(self, num_envs: int | None = None) -> None:
        batch = [] if num_envs is None else [num_envs]
        super().__init__(batch_size=batch)
        self.observation_spec = Composite(observation=Unbounded(shape=(*batch, 1)),
                                          shape=batch)
        self.action_spec = Bounded(-1.0, 1.0, shape=(*batch, 1))
        self.reward_spec = Unbounded(shape=(*batch, 1))
        self.rng = torch.Generator().manual_seed(0)
        self.x = torch.zeros(*batch, 1)

    def _reset(self, tensordict: TensorDict | None = None) -> TensorDict:
        x0 = torch.rand(self.x.shape, generator=self.rng) * 2 - 1
        if tensordict is not None and "_reset" in tensordict.keys():
            x0 = torch.where(tensordict["_reset"].reshape(self.x.shape), x0, self.x)
        self.x = x0
        return TensorDict({"observation": self.x.clone()}, self.batch_size)

    def _step(self, tensordict: TensorDict) -> TensorDict:
        self.x = (self.x + 0.2 * tensordict["action"].clamp(-1, 1)).clamp(-2, 2)
        false = torch.zeros(self.x.shape, dtype=torch.bool)
        return TensorDict({"observation": self.x.clone(), "reward": -(self.x ** 2),
                           "done": false, "terminated": false.clone()}, self.batch_size)

    def _set_seed(self, seed: int | None) -> None:
        self.rng.manual_seed(0 if seed is None else int(seed))


def make_point_mass(num_envs: int | None = None) -> TransformedEnv:
    return TransformedEnv(PointMass1D(num_envs), StepCounter(max_steps=25))


POINT_NETS = NetworkConfig(obs_dim=1, action_dim=1, actor_hidden=(32, 32),
                           critic_obs_units=32, critic_action_units=16, critic_hidden=(32,))


def small_config(**changes: object) -> DDPGConfig:
    base = dict(batch_size=4, updates_per_block=12, buffer_size=500, lr_actor=1e-3,
                lr_critic=1e-3)
    base.update(changes)
    return DDPGConfig(**base)


def max_abs_diff(a: TensorDict, b: TensorDict) -> float:
    return max(float((a[k] - b[k]).abs().max()) for k in a.keys(True, True))


def assert_td_equal(a: TensorDict, b: TensorDict) -> None:
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key



def agent_adam_states(ens: DDPGEnsemble, i: int) -> list[dict[str, torch.Tensor]]:
    """Agent ``i``'s Adam state, one dict per stacked parameter."""
    return [{k: (v[i] if v.ndim else v) for k, v in state.items()}
            for state in ens.adam.optimizer.state.values()]
# -- the newest-episode sampler ----------------------------------------------------------
def test_forced_schedule_batch_one_every_window_and_prefix() -> None:
    counts = forced_counts(0.05, 1, 3000)
    # the paper's block: 1000 updates of batch 1 -> at least 50 newest draws
    assert int(counts[:1000].sum()) == 50
    # every prefix holds at least ceil(0.05 n) >= 5% newest draws
    prefix = counts.cumsum(0)
    n = torch.arange(1, 3001)
    assert bool((prefix * 20 >= n).all())
    # any 20 consecutive draws hold at least one, any 1000 at least 50
    for window, least in ((20, 1), (1000, 50)):
        sums = counts.unfold(0, window, 1).sum(-1)
        assert int(sums.min()) >= least
    # an irrational-ish fraction: the prefix rule still holds exactly
    c = forced_counts(0.07, 1, 997).cumsum(0)
    assert bool((c >= 0.07 * torch.arange(1, 998)).all())


def test_forced_schedule_large_batches() -> None:
    counts = forced_counts(0.05, 256, 7)
    assert counts.tolist() == [13] * 7  # ceil(12.8): >= 5% of every batch
    assert forced_counts(0.0, 256, 3).tolist() == [0, 0, 0]


def test_sampler_forced_draws_come_from_last_completed_episode() -> None:
    rb = buffer(1000, batch_size=1)
    rb.extend(transitions([300, 200]))
    rb.extend(transitions([40], start=500, last_open=True))  # running, not completed
    assert rb.sampler.newest_range(rb.storage) == (300, 500)
    rb.sampler.start_block()
    data, info = rb.sample(1000, return_info=True)
    forced = info["newest"]
    assert int(forced.sum()) == 50
    w = data["w"]
    assert bool(((w[forced] >= 300) & (w[forced] < 500)).all())
    # the guarantee counts only forced draws; the real share is at least as large
    newest_share = float(((w >= 300) & (w < 500)).float().mean())
    assert newest_share >= 0.05
    # forced draws sit at draws 0, 20, 40, ...
    assert torch.nonzero(forced).squeeze(-1).tolist() == list(range(0, 1000, 20))


def test_sampler_current_mode_and_first_episode() -> None:
    rb = buffer(100, newest="current")
    rb.extend(transitions([10], last_open=True))
    # no completed episode yet: the running one in both modes
    assert rb.sampler.newest_range(rb.storage) == (0, 10)
    rb.extend(transitions([5, 7], start=10))
    rb.extend(transitions([3], start=22, last_open=True))
    assert rb.sampler.newest_range(rb.storage) == (22, 25)
    rb2 = buffer(100)
    rb2.extend(transitions([10, 5, 7, 3], last_open=True))
    assert rb2.sampler.newest_range(rb2.storage) == (15, 22)
    # episodes arriving one write at a time, and an episode spread over two writes
    rb3 = buffer(100)
    for chunk in ([30], [20]):
        rb3.extend(transitions(chunk, start=len(rb3)))
        rb3.sample(1)
    assert rb3.sampler.newest_range(rb3.storage) == (30, 50)
    rb3.extend(transitions([8], start=50, last_open=True))
    rb3.extend(transitions([4], start=58))
    assert rb3.sampler.newest_range(rb3.storage) == (50, 62)


def test_sampler_free_draws_uniform_and_forced_uniform_over_episode() -> None:
    size = 60
    rb = buffer(size, fraction=0.25, batch_size=64, seed=3)
    rb.extend(transitions([20, 25, 15]))  # newest completed: the last 15 transitions
    data, info = rb.sample(64 * 400, return_info=True)
    forced = info["newest"]
    assert int(forced.sum()) == 16 * 400
    free = torch.bincount(data["w"][~forced], minlength=size).double()
    newest = torch.bincount(data["w"][forced] - 45, minlength=15).double()
    assert int(newest.sum()) == int(forced.sum())  # all forced draws in [45, 60)

    def chi2(counts: torch.Tensor) -> float:
        expected = counts.sum() / counts.numel()
        return float(((counts - expected) ** 2 / expected).sum())

    # 99.9% quantiles of chi-square with 59 and 14 degrees of freedom: 98.3 and 36.1
    assert chi2(free) < 98.3
    assert chi2(newest) < 36.1
    # and the test is sharp: a biased sampler fails it
    assert chi2(free + torch.linspace(0, 300, size, dtype=torch.float64)) > 98.3


def test_sampler_wraps_around_the_storage() -> None:
    rb = buffer(50, fraction=0.5, batch_size=10)
    rb.extend(transitions([30, 15]))  # 45 written
    rb.extend(transitions([12], start=45))  # writes 45..56 -> indices 45..49, 0..6
    assert rb.sampler.newest_range(rb.storage) == (45, 57)
    assert rb.sampler.newest_indices(rb.storage).tolist() == [45, 46, 47, 48, 49, 0, 1, 2, 3,
                                                             4, 5, 6]
    data, info = rb.sample(100, return_info=True)
    w = data["w"][info["newest"]]
    assert bool(((w >= 45) & (w < 57)).all())
    # an episode longer than the buffer is clipped to what is still stored
    rb.extend(transitions([120], start=57))
    assert rb.sampler.newest_range(rb.storage) == (127, 177)


def test_sampler_rejects_non_round_robin_writes_and_bad_requests() -> None:
    rb = buffer(100, batch_size=4)
    rb.extend(transitions([10]))
    rb.sampler.extend(torch.tensor([50, 51]))  # not where a round-robin writer writes
    with pytest.raises(RuntimeError, match="round-robin"):
        rb.sample(4)
    rb2 = buffer(100, batch_size=4)
    rb2.extend(transitions([10]))
    with pytest.raises(ValueError, match="whole batches"):
        rb2.sample(6)
    with pytest.raises(ValueError, match="fraction"):
        NewestEpisodeSampler(1.5)
    with pytest.raises(ValueError, match="newest"):
        NewestEpisodeSampler(0.05, newest="oldest")  # type: ignore[arg-type]
    with pytest.raises(RuntimeError, match="empty"):
        buffer(10).sample(1)


def test_sampler_state_round_trip_continues_identically() -> None:
    rb = buffer(200, batch_size=2, seed=5)
    rb.extend(transitions([30, 40], last_open=True))
    rb.sample(20)
    state = rb.state_dict()
    rb2 = buffer(200, batch_size=2, seed=99)
    rb2.load_state_dict(state)
    a, b = rb.sample(40), rb2.sample(40)
    assert torch.equal(a["w"], b["w"])

# -- the noise schedule ------------------------------------------------------------------
def test_noise_schedule_paper_values() -> None:
    schedule = NoiseSchedule()
    expected = {0: 0.15, 49: 0.15, 50: 0.10, 99: 0.10, 100: 0.05, 10_000: 0.05}
    for episode, fraction in expected.items():
        assert schedule.fraction(episode) == pytest.approx(fraction)
    vec = schedule.fractions(torch.tensor(list(expected)))
    assert torch.allclose(vec, torch.tensor(list(expected.values())))
    custom = NoiseSchedule(((2, 0.3), (3, 0.2)))  # finite last stage holds afterwards
    assert [custom.fraction(e) for e in range(7)] == [0.3, 0.3, 0.2, 0.2, 0.2, 0.2, 0.2]
    assert NoiseSchedule.from_list(custom.to_list()) == custom
    with pytest.raises(ValueError, match="last stage"):
        NoiseSchedule(((None, 0.1), (5, 0.2)))
    with pytest.raises(ValueError, match=">= 1 episode"):
        NoiseSchedule(((0, 0.1),))


def test_noise_module_std_follows_episodes_and_range() -> None:
    low, high = -0.785, 0.785  # the hexapod's joint range
    noise = ScheduledGaussianNoise(low, high, 18, seed=1)
    zero = TensorDict({"action": torch.zeros(4000, 18)}, [4000])
    for episode, fraction in ((0, 0.15), (49, 0.15), (50, 0.10), (99, 0.10), (100, 0.05)):
        noise.set_episode(episode)
        with set_exploration_type(ExplorationType.RANDOM):
            out = noise(zero.clone())["action"]
        assert float(out.std()) == pytest.approx(fraction * (high - low), rel=0.03)
        assert float(out.abs().max()) <= float(noise.high[0])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.equal(noise(zero.clone())["action"], zero["action"])
    # the episode counter advances with end_episode and checkpoints with the generator
    noise.set_episode(0)
    noise.end_episode(50)
    assert float(noise.fraction) == pytest.approx(0.10)
    state = io.BytesIO()
    torch.save(noise.state_dict(), state)
    other = ScheduledGaussianNoise(low, high, 18, seed=7)
    state.seek(0)
    other.load_state_dict(torch.load(state, weights_only=False))
    assert float(other.fraction) == pytest.approx(0.10)
    with set_exploration_type(ExplorationType.RANDOM):
        assert torch.equal(noise(zero[:3].clone())["action"], other(zero[:3].clone())["action"])


def test_noise_module_per_agent_counters() -> None:
    noise = ScheduledGaussianNoise(-1.0, 1.0, 6, num_agents=3, seed=[1, 2, 3])
    noise.end_episode(torch.tensor([0, 50, 100]))
    assert torch.allclose(noise.fraction, torch.tensor([0.15, 0.10, 0.05]))
    noise.end_episode(60, agent=0)
    assert torch.allclose(noise.fraction, torch.tensor([0.10, 0.10, 0.05]))
    out = noise.perturb(torch.zeros(3, 5000, 6))
    assert torch.allclose(out.std(dim=(1, 2)), torch.tensor([0.2, 0.2, 0.1]), rtol=0.03)
    with pytest.raises(ValueError, match="num_agents"):
        noise.perturb(torch.zeros(2, 6))


@pytest.mark.parametrize("num_agents", [None, 3])
def test_noise_draws_are_the_seeded_gaussians_scaled_by_the_schedule(num_agents) -> None:
    """Each draw is ``randn`` of the agent's own generator (seeded with its seed) times
    ``fraction(episode) * (high - low)``, clamped; the TensorDict face and ``perturb``
    consume the same stream, and a checkpoint continues it."""
    low = torch.tensor([-1.0, -0.5, -2.0])
    high = torch.tensor([1.0, 0.5, 0.0])
    seeds = [11, 12, 13]
    count = 1 if num_agents is None else num_agents
    noise = ScheduledGaussianNoise(low, high, 3, num_agents=num_agents,
                                   seed=seeds if num_agents else seeds[0])
    gens = [torch.Generator().manual_seed(s) for s in seeds[:count]]
    episodes = torch.zeros(count, dtype=torch.long)
    action = torch.rand(count, 4, 3) * (high - low) + low

    def expected() -> torch.Tensor:
        frac = torch.tensor([NoiseSchedule().fraction(int(e)) for e in episodes],
                            dtype=torch.float32)
        draws = torch.stack([torch.randn(4, 3, generator=g) for g in gens])
        sigma = frac.reshape(count, 1, 1) * (high - low)
        return torch.clamp(action + draws * sigma, low, high)

    def shaped(x: torch.Tensor) -> torch.Tensor:
        return x[0] if num_agents is None else x

    for ended in (0, 49, 1, 30, 20):  # crosses the 15% -> 10% -> 5% stages
        noise.end_episode(ended if num_agents is None else torch.full((count,), ended))
        episodes += ended
        assert torch.equal(noise.perturb(shaped(action)), shaped(expected()))
        with set_exploration_type(ExplorationType.RANDOM):
            out = noise(TensorDict({"action": shaped(action)}, []))["action"]
        assert torch.equal(out, shaped(expected()))
    saved = noise.state_dict()
    other = ScheduledGaussianNoise(low, high, 3, num_agents=num_agents,
                                   seed=[0, 0, 0] if num_agents else 0)
    other.load_state_dict(saved)
    assert torch.equal(other.sigma, noise.sigma)
    assert torch.equal(other.perturb(shaped(action)), shaped(expected()))


def test_flush_denormal_context_sets_and_restores() -> None:
    tiny = torch.tensor([1e-39])  # subnormal in float32
    assert not flush_denormal_is_on()
    with flush_denormal():
        assert flush_denormal_is_on() and float(tiny * 1.0) == 0.0
    assert not flush_denormal_is_on() and float(tiny * 1.0) > 0.0
    with flush_denormal(enabled=False):
        assert not flush_denormal_is_on()

# -- configs -----------------------------------------------------------------------------
def test_config_presets_and_validation() -> None:
    paper = DDPG_PRESETS["paper"]
    assert (paper.lr_actor, paper.lr_critic, paper.gamma, paper.tau) == (1e-4, 1e-4, 0.99,
                                                                         0.01)
    assert (paper.buffer_size, paper.updates_per_block, paper.batch_size,
            paper.newest_fraction) == (2_000_000, 1000, 1, 0.05)
    assert paper.noise == NoiseSchedule() and paper.target_update == "block"
    assert DDPGConfig.from_dict(DDPG_PRESETS["fast"].to_dict()) == DDPG_PRESETS["fast"]
    assert ddpg_preset("fast", tau=0.02).tau == 0.02
    with pytest.raises(ValueError, match="slow"):
        ddpg_preset("slow")
    with pytest.raises(ValueError, match="tau"):
        DDPGConfig(tau=0.0)
    with pytest.raises(ValueError, match="target_update"):
        DDPGConfig(target_update="sometimes")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="lr"):
        DDPGConfig.from_dict({"lr": 1e-3})


# -- learning ----------------------------------------------------------------------------
def collect_and_train(ens: DDPGEnsemble, *, frames_per_agent: int, frames_per_batch: int,
                      seed: int = 0) -> list[list[float]]:
    """Trains ``ens`` through a TorchRL Collector over ``num_agents`` point masses.

    Returns every finished episode's return, per agent.
    """
    n = ens.num_agents
    collector = Collector(make_point_mass(n), ens.exploration_policy,
                          frames_per_batch=n * frames_per_batch,
                          total_frames=n * frames_per_agent,
                          exploration_type=ExplorationType.RANDOM,
                          auto_register_policy_transforms=False)
    collector.set_seed(seed)
    returns: list[list[float]] = [[] for _ in range(n)]
    running = [0.0] * n
    try:
        for batch in collector:
            for i in range(n):
                rewards = batch[i].get(("next", "reward")).reshape(-1).tolist()
                dones = batch[i].get(("next", "done")).reshape(-1).tolist()
                for r, d in zip(rewards, dones, strict=True):
                    running[i] += r
                    if d:
                        returns[i].append(running[i])
                        running[i] = 0.0
            ens.observe(batch)
            if ens.ready():
                ens.train_block()
    finally:
        collector.shutdown()
    return returns


def test_ensemble_learns_point_mass_through_a_collector() -> None:
    """Return of a 25-step point-mass task rises from -13..-50 (random init) to near 0.

    With this budget, the 8 agents of ensemble seeds 0, 2, 4, 6 (collector seeds 0-3)
    ended between -0.4 and -1.15 (the optimum is about -0.6 for x0 ~ U(-1, 1), and the
    last episodes still explore); the test uses ensemble seed 0.
    """
    cfg = DDPGConfig(lr_actor=3e-3, lr_critic=3e-3, tau=0.02, batch_size=32,
                     updates_per_block=50, buffer_size=10_000, target_update="update",
                     noise=NoiseSchedule(((None, 0.1),)))
    ens = DDPGEnsemble(cfg, POINT_NETS, 2, seed=0)
    returns = collect_and_train(ens, frames_per_agent=1500, frames_per_batch=100)
    for agent_returns in returns:
        assert len(agent_returns) == 60
        first, last = sum(agent_returns[:8]) / 8, sum(agent_returns[-8:]) / 8
        # stated margin: at least 6 return units better, and within 1.5 of the optimum
        assert last > first + 6.0, (first, last)
        assert last > -2.0, (first, last)
    assert ens.episodes.tolist() == [60, 60] and ens.env_steps.tolist() == [1500, 1500]
    assert ens.updates == 15 * 50


def test_reference_train_ddpg_callback_can_stop_and_sees_each_block() -> None:
    agent = DDPGAgent(small_config(updates_per_block=2), POINT_NETS, seed=0)
    seen: list[int] = []

    def stop_after_three(agent: DDPGAgent, result: object) -> bool:
        seen.append(agent.env_steps)
        return len(seen) == 3

    result = train_ddpg(make_point_mass, agent, total_frames=10_000, frames_per_batch=50,
                        callback=stop_after_three)
    assert seen == [50, 100, 150] and result.frames == 150 and agent.blocks == 3
    with pytest.raises(ValueError, match="total_frames"):
        train_ddpg(make_point_mass, agent, total_frames=0)


def test_train_block_updates_and_targets_follow_the_mode() -> None:
    data = transitions([50, 50], obs_dim=WALKER.obs_dim, action_dim=WALKER.action_dim)
    ens = DDPGEnsemble(small_config(target_update="block"), WALKER, 1, seed=1)
    ens.observe(data, agent=0)
    before = ens.snapshot(0)
    targets_before = ens.target_actor_params[0].clone()
    ens.train_block()
    after = ens.snapshot(0)
    assert max_abs_diff(before["actor"], after["actor"]) > 0
    # one soft update per block: target = (1 - tau) * old target + tau * new params
    expected = targets_before.apply(lambda t, p: t.lerp(p, 0.01), after["actor"])
    assert max_abs_diff(expected, ens.target_actor_params[0]) < 1e-7
    with pytest.raises(RuntimeError, match="empty"):
        DDPGEnsemble(small_config(), WALKER, 1).train_block()


def test_observe_rejects_batched_streams_and_missing_keys() -> None:
    ens = DDPGEnsemble(small_config(), SMALL, 2)
    data = transitions([5], obs_dim=3, action_dim=2)
    with pytest.raises(ValueError, match="time-ordered"):
        ens.observe(torch.stack([data, data]), agent=0)
    with pytest.raises(ValueError, match="num_agents=2"):
        ens.observe(torch.stack([data, data, data]))
    with pytest.raises(KeyError, match="lack"):
        ens.observe(data.exclude(("next", "terminated")), agent=1)
    with pytest.raises(IndexError):
        ens.observe(data, agent=2)


def test_replay_buffers_allocate_without_torchrl_info_lines() -> None:
    """The first write to each agent's lazy storage logs nothing at INFO; other TorchRL
    logging (its level, warnings) is left as it was."""
    records: list[logging.LogRecord] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record)

    logger = logging.getLogger("torchrl")
    handler = Keep(level=logging.DEBUG)
    logger.addHandler(handler)
    level = logger.level
    try:
        logger.setLevel(logging.INFO)
        ens = DDPGEnsemble(small_config(), SMALL, 3)
        ens.observe(torch.stack([transitions([5], obs_dim=3, action_dim=2)] * 3))
        assert [len(rb) for rb in ens.replays] == [5, 5, 5]
        assert not [r for r in records if "LazyTensorStorage" in r.getMessage()]
        assert logger.level == logging.INFO
        # the same write through a plain TorchRL buffer does log it: the check is sharp
        plain = ReplayBuffer(storage=LazyTensorStorage(10))
        plain.extend(transitions([5]))
        assert [r for r in records if "Initialized LazyTensorStorage" in r.getMessage()]
        # a logger set to DEBUG by the user keeps everything
        records.clear()
        logger.setLevel(logging.DEBUG)
        rb = ReplayBuffer(storage=LazyTensorStorage(10))
        extend_quietly(rb, transitions([5]))
        assert [r for r in records if "LazyTensorStorage" in r.getMessage()]
    finally:
        logger.setLevel(level)
        logger.removeHandler(handler)


def test_snapshot_and_load_snapshot_carry_actor_and_critic() -> None:
    ens = DDPGEnsemble(small_config(), WALKER, 2, seed=1)
    ens.observe(transitions([40, 30], obs_dim=17, action_dim=6, seed=1), agent=0)
    ens.observe(transitions([25, 25], obs_dim=17, action_dim=6, seed=2), agent=1)
    ens.train_block()
    elite = ens.snapshot(0)
    adam_before = [s["exp_avg"].clone() for s in agent_adam_states(ens, 1)]
    buffer_before, episodes_before = len(ens.replays[1]), int(ens.noise.episode[1])
    ens.load_snapshot(1, elite)
    obs = torch.randn(16, 17)
    actions = ens.actor_forward(torch.stack([obs, obs]))
    assert torch.equal(actions[0], actions[1])
    actor, critic = build_actor(WALKER), build_critic(WALKER)
    td = TensorDict({"observation": obs, "action": torch.rand(16, 6)}, [16])
    with torch.no_grad():
        TensorDict.from_module(actor).update_(ens.snapshot(1)["actor"])
        TensorDict.from_module(critic).update_(ens.snapshot(1)["critic"])
        torch.testing.assert_close(actor(td.clone())["action"], actions[1])
        q = ens.batched_critic(ens._critic_compute, torch.stack([obs, obs]),
                               torch.stack([td["action"], td["action"]]))
        torch.testing.assert_close(critic(td.clone())["state_action_value"], q[1])
    assert_td_equal(ens.snapshot(1), elite)
    # targets reset to the elite; Adam moments, replay buffer, noise position kept
    assert_td_equal(ens.target_actor_params[1], elite["actor"])
    assert_td_equal(ens.target_critic_params[1], elite["critic"])
    for old, state in zip(adam_before, agent_adam_states(ens, 1), strict=True):
        assert torch.equal(old, state["exp_avg"])
    assert len(ens.replays[1]) == buffer_before
    assert int(ens.noise.episode[1]) == episodes_before
    # the snapshot is a copy: training on does not change it
    saved = elite.clone()
    ens.train_block()
    assert_td_equal(elite, saved)
    # an elite of the other robot is refused, naming the entry
    hexapod = DDPGEnsemble(small_config(), domain_network("hexapod"), 1).snapshot(0)
    with pytest.raises(ValueError, match="shape"):
        ens.load_snapshot(1, hexapod)
    with pytest.raises(KeyError, match="critic"):
        ens.load_snapshot(1, TensorDict({"actor": elite["actor"]}, []))


# -- the batched ensemble ----------------------------------------------------------------
def _stacked_batch(n: int, batch: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    term = torch.rand(n, batch, 1, generator=g) < 0.3
    return {"observation": torch.randn(n, batch, 17, generator=g),
            "action": torch.rand(n, batch, 6, generator=g) * 2 - 1,
            "next_observation": torch.randn(n, batch, 17, generator=g),
            "next_reward": torch.randn(n, batch, 1, generator=g), "next_terminated": term}


@pytest.mark.parametrize("n", [1, 3])
def test_batched_loss_equals_torchrl_ddpg_loss_per_agent(n: int) -> None:
    ens = DDPGEnsemble(small_config(), WALKER, n, seed=7)
    with torch.no_grad():  # make targets differ from the online networks
        for td in (ens.target_actor_params, ens.target_critic_params):
            td.apply_(lambda x: x + 0.01 * torch.randn_like(x))
    b = _stacked_batch(n, 5)
    y = td0_target(ens.batched_actor, ens.batched_critic, ens._target_actor_compute,
                   ens._target_critic_compute, next_obs=b["next_observation"],
                   reward=b["next_reward"], terminated=b["next_terminated"], gamma=0.99)
    la, lv, _ = ddpg_losses(ens.batched_actor, ens.batched_critic, ens._actor_compute,
                            ens._critic_compute, obs=b["observation"], action=b["action"], target=y)
    (la + lv).sum().backward()
    for i in range(n):
        actor, critic = build_actor(WALKER), build_critic(WALKER)
        with torch.no_grad():
            TensorDict.from_module(actor).update_(ens.actor_params[i])
            TensorDict.from_module(critic).update_(ens.critic_params[i])
        loss = DDPGLoss(actor, critic, delay_actor=True, delay_value=True)
        loss.make_value_estimator(ValueEstimators.TD0, gamma=0.99)
        loss.target_actor_network_params.update_(ens.target_actor_params[i])
        loss.target_value_network_params.update_(ens.target_critic_params[i])
        td = TensorDict({"observation": b["observation"][i], "action": b["action"][i],
                         ("next", "observation"): b["next_observation"][i],
                         ("next", "reward"): b["next_reward"][i],
                         ("next", "done"): b["next_terminated"][i],
                         ("next", "terminated"): b["next_terminated"][i]}, [5])
        out = loss(td)
        assert float(out["loss_actor"].detach()) == pytest.approx(float(la[i]), rel=1e-5)
        assert float(out["loss_value"].detach()) == pytest.approx(float(lv[i]), rel=1e-5)
        (out["loss_actor"] + out["loss_value"]).backward()
        for mine, params in ((ens._actor_compute, loss.actor_network_params),
                             (ens._critic_compute, loss.value_network_params)):
            for key, p in params.items(True, True):
                if p.requires_grad:
                    grad = mine[".".join(key[1:])].grad
                    grad = grad.transpose(-1, -2) if grad.ndim == 3 else grad
                    assert torch.allclose(grad[i], p.grad, atol=1e-6), key


def test_one_adam_over_stacked_params_equals_independent_adams() -> None:
    g = torch.Generator().manual_seed(0)
    stacked = torch.randn(4, 7, 5, generator=g).requires_grad_(True)
    singles = [stacked[i].detach().clone().requires_grad_(True) for i in range(4)]
    opt = torch.optim.Adam([stacked], lr=1e-2, fused=True)
    opts = [torch.optim.Adam([p], lr=1e-2, fused=True) for p in singles]
    for _ in range(5):
        grads = torch.randn(4, 7, 5, generator=g) * torch.tensor([1e-3, 1.0, 10.0, 1e2]
                                                                  ).reshape(4, 1, 1)
        stacked.grad = grads.clone()
        opt.step()
        for i, (p, o) in enumerate(zip(singles, opts, strict=True)):
            p.grad = grads[i].clone()
            o.step()
    for i, p in enumerate(singles):
        assert torch.equal(stacked.detach()[i], p.detach())


@pytest.mark.parametrize("nets", ["walker2d", "hexapod"])
def test_ensemble_agents_do_not_depend_on_the_ensemble_size(nets: str) -> None:
    """Agent i of an n-agent ensemble is bit-identical to the same agent in a 1-agent one.

    This is what lets a run split its agents over processes (the Ray backend) and still
    give the same map. The hexapod's tensors (e.g. 300-element biases) are where fused
    Adam over stacked tensors broke it: its scalar tail rounds differently.
    """
    net = WALKER if nets == "walker2d" else domain_network("hexapod")
    cfg = small_config(updates_per_block=4, lr_critic=3e-4, batch_size=8)
    data = [transitions([30, 30], obs_dim=net.obs_dim, action_dim=net.action_dim, seed=i)
            for i in range(3)]
    whole = DDPGEnsemble(cfg, net, 3, seed=5)
    whole.observe(torch.stack(data))
    singles = [DDPGEnsemble(cfg, net, 1, seed=5 + i) for i in range(3)]
    for i, single in enumerate(singles):
        single.observe(torch.stack(data[i:i + 1]))
    for _ in range(3):
        whole.train_block()
        for single in singles:
            single.train_block()
    for i, single in enumerate(singles):
        assert_td_equal(whole.snapshot(i), single.snapshot(0))
    for p, q in zip(agent_adam_states(whole, 2), agent_adam_states(singles[2], 0),
                    strict=True):
        assert torch.equal(p["exp_avg_sq"], q["exp_avg_sq"])
        assert torch.equal(p["step"], q["step"])


@pytest.mark.skipif(not fused_kernel_available(), reason="kernel step not checked here")
def test_per_agent_adam_steps_each_agent_like_a_lone_fused_adam() -> None:
    g = torch.Generator().manual_seed(0)
    # 300 elements: the fused kernel's scalar tail differs for the stacked tensor
    stacked = [torch.randn(3, 4, 75, generator=g).requires_grad_(True),
               torch.randn(3, 7, generator=g).requires_grad_(True)]
    lone = [[p[i].detach().clone().requires_grad_(True) for p in stacked] for i in range(3)]
    adam = PerAgentAdam([([stacked[0]], 1e-2), ([stacked[1]], 3e-3)], 3)
    assert adam.use_kernel
    lone_adams = [torch.optim.Adam([{"params": [a], "lr": 1e-2}, {"params": [b], "lr": 3e-3}],
                                   fused=True) for a, b in lone]
    for _ in range(4):
        grads = [torch.randn(p.shape, generator=g) for p in stacked]
        adam.step(grads)
        for i, (params, opt) in enumerate(zip(lone, lone_adams, strict=True)):
            for p, grad in zip(params, grads, strict=True):
                p.grad = grad[i].clone()
            opt.step()
    for i, params in enumerate(lone):
        for p, q in zip(stacked, params, strict=True):
            assert torch.equal(p.detach()[i], q.detach())
        state = adam.optimizer.state[stacked[1]]
        assert torch.equal(state["exp_avg_sq"][i], lone_adams[i].state[params[1]]["exp_avg_sq"])
        assert torch.equal(state["step"], lone_adams[i].state[params[1]]["step"])
    with pytest.raises(ValueError, match="2 gradients"):
        adam.step(grads[:1])


@pytest.mark.skipif(not fused_kernel_available(), reason="kernel step not checked here")
def test_per_agent_adam_public_fallback_gives_the_same_update() -> None:
    """The public ``optimizer.step()`` on the stacked tensors (the fallback) gives the kernel
    step's update within float rounding, and either loads the other's state."""
    cfg = small_config(updates_per_block=6, lr_critic=3e-4)
    runs = []
    for kernel in (True, False):
        ens = DDPGEnsemble(cfg, WALKER, 2, seed=5)
        ens.adam.use_kernel = kernel
        ens.observe(torch.stack([transitions([30, 30], obs_dim=17, action_dim=6, seed=i)
                                 for i in range(2)]))
        ens.train_block()
        ens.train_block()
        runs.append(ens)
    for i in range(2):
        a, b = runs[0].snapshot(i), runs[1].snapshot(i)
        for key in a.keys(True, True):
            torch.testing.assert_close(a[key], b[key], rtol=1e-5, atol=1e-6)
    for p, q in zip(runs[0].adam.optimizer.state.values(),
                    runs[1].adam.optimizer.state.values(), strict=True):
        assert p.keys() == q.keys() and p["step"].dtype == q["step"].dtype
        torch.testing.assert_close(p["exp_avg_sq"], q["exp_avg_sq"], rtol=1e-4, atol=1e-9)
        assert torch.equal(p["step"], q["step"])
    # the state written by either step loads into the other, which continues from it
    for src, dst in ((0, 1), (1, 0)):
        buf = io.BytesIO()
        torch.save(runs[src].adam.state_dict(), buf)
        buf.seek(0)
        runs[dst].adam.load_state_dict(torch.load(buf))
        runs[dst].train_block()
    assert all(float(s["step"]) == 24 for s in runs[0].adam.optimizer.state.values())


def test_per_agent_adam_falls_back_to_the_public_step_on_unchecked_torch(monkeypatch) -> None:
    stacked = torch.randn(3, 4, 5).requires_grad_(True)
    monkeypatch.setattr(per_agent_adam.torch, "__version__", "9.1.0")
    assert not fused_kernel_available()
    with pytest.warns(RuntimeWarning, match="not checked for torch 9.1.0"):
        adam = PerAgentAdam([([stacked], 1e-2)], 3)
    assert not adam.use_kernel
    with pytest.raises(RuntimeError, match="not checked"):
        PerAgentAdam([([stacked], 1e-2)], 3, use_kernel=True)
    grad = torch.randn(3, 4, 5)
    before = stacked.detach().clone()
    adam.step([grad])
    reference = before.clone().requires_grad_(True)
    reference.grad = grad.clone()
    torch.optim.Adam([reference], lr=1e-2, fused=True).step()
    assert torch.equal(stacked.detach(), reference.detach())


@pytest.mark.parametrize("target_update", ["block", "update"])
def test_ensemble_agent_evolves_like_a_lone_agent(target_update: str) -> None:
    cfg = small_config(target_update=target_update, updates_per_block=20)
    n = 3
    ens = DDPGEnsemble(cfg, WALKER, n, seed=10)
    lone = [DDPGAgent(cfg, WALKER, seed=10 + i) for i in range(n)]
    for block in range(3):
        data = [transitions([45, 35, 40], obs_dim=17, action_dim=6, seed=10 * block + i)
                for i in range(n)]
        ended = ens.observe(torch.stack(data))
        assert ended.tolist() == [3, 3, 3]
        for agent, stream in zip(lone, data, strict=True):
            agent.observe(stream)
        stats = ens.train_block()
        lone_stats = [a.train_block() for a in lone]
        assert torch.allclose(stats["loss_value"],
                              torch.tensor([s["loss_value"] for s in lone_stats]), rtol=1e-4)
    for i in range(n):
        assert max_abs_diff(ens.snapshot(i), lone[i].snapshot()) < 1e-5
        assert max_abs_diff(ens.target_critic_params[i],
                            lone[i].loss.target_value_network_params.data) < 1e-5
    obs = torch.randn(n, 17)
    single = torch.stack([lone[i].act(TensorDict({"observation": obs[i]}, []), explore=True
                                      )["action"] for i in range(n)])
    assert torch.allclose(ens.act(obs, explore=True), single, atol=1e-5)


def test_ensemble_act_observe_snapshot_and_errors() -> None:
    n = 4
    ens = DDPGEnsemble(small_config(), SMALL, n, seed=0)
    obs = torch.randn(n, 6, 3)
    det = ens.act(obs, explore=False)
    assert det.shape == (n, 6, 2)
    assert torch.equal(ens.act(obs, explore=False), det)
    assert not torch.equal(ens.act(obs, explore=True), det)
    # the TensorDict face used by collectors over an env of batch size [n]
    td = TensorDict({"observation": obs[:, 0]}, [n])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.equal(ens.exploration_policy(td)["action"], det[:, 0])
    with pytest.raises(ValueError, match="num_agents"):
        ens.act(torch.randn(3, 3), explore=False)
    # per-agent observe only touches that agent's buffer and counter
    ens.observe(transitions([5, 5], obs_dim=3, action_dim=2), agent=2)
    assert [len(rb) for rb in ens.replays] == [0, 0, 10, 0]
    assert ens.episodes.tolist() == [0, 0, 2, 0]
    assert not ens.ready()
    with pytest.raises(RuntimeError, match="empty"):
        ens.train_block()
    # load_snapshot changes agent i only, actor and critic and targets
    other = DDPGEnsemble(small_config(), SMALL, 1, seed=99).snapshot(0)
    before = [ens.snapshot(i) for i in range(n)]
    ens.load_snapshot(1, other)
    assert_td_equal(ens.snapshot(1), other)
    assert_td_equal(ens.target_critic_params[1], other["critic"])
    for i in (0, 2, 3):
        assert_td_equal(ens.snapshot(i), before[i])
    with pytest.raises(IndexError):
        ens.snapshot(n)


@pytest.mark.parametrize("include_replay", [True, False])
def test_ensemble_state_dict_round_trip_is_bit_exact(include_replay: bool) -> None:
    cfg = small_config(updates_per_block=8, target_update="update")
    n = 2
    ens = DDPGEnsemble(cfg, SMALL, n, seed=3)
    data = torch.stack([transitions([20, 20], obs_dim=3, action_dim=2, seed=i)
                        for i in range(n)])
    ens.observe(data)
    ens.train_block()
    buf = io.BytesIO()
    torch.save(ens.state_dict(include_replay=include_replay), buf)
    buf.seek(0)
    clone = DDPGEnsemble(cfg, SMALL, n, seed=50)
    clone.load_state_dict(torch.load(buf, weights_only=False))
    for i in range(n):
        assert_td_equal(ens.snapshot(i), clone.snapshot(i))
    assert_td_equal(ens.target_critic_params, clone.target_critic_params)
    if not include_replay:
        assert [len(rb) for rb in clone.replays] == [0] * n
        for rb in ens.replays:
            rb.empty()
    more = torch.stack([transitions([10, 15], obs_dim=3, action_dim=2, seed=10 + i)
                        for i in range(n)])
    for e in (ens, clone):
        e.observe(more)
        e.train_block()
    for i in range(n):
        assert_td_equal(ens.snapshot(i), clone.snapshot(i))
    obs = torch.randn(n, 3)
    assert torch.equal(ens.act(obs, explore=True), clone.act(obs, explore=True))
    assert math.isfinite(float(ens.train_block()["loss_value"].sum()))
