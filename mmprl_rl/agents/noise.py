"""The paper's exploration noise: Gaussian, std a scheduled share of the control range.

Paper Sec. IV-D: "for the first 50 episodes we add zero-mean Gaussian noise to the actions
with 15% of the control range as standard deviation. As for the next 50 episodes we reduce
the standard deviation to 10% of the control range. Finally, we further reduce the
standard deviation to 5% of the control range for the remaining episodes."

:class:`NoiseSchedule` is that rule as data (a list of ``(episodes, fraction)`` stages);
:class:`ScheduledGaussianNoise` applies it as a TorchRL exploration module (a subclass of
:class:`~torchrl.modules.AdditiveGaussianModule`, so it only perturbs actions under
``ExplorationType.RANDOM``, e.g. inside a collector, and leaves them alone under
``DETERMINISTIC``). Its sigma follows an episode counter instead of TorchRL's per-frame
linear annealing, and it draws from its own ``torch.Generator`` so that its draws, like its
episode counter, are part of its ``state_dict`` (bit-exact checkpoints). For an ensemble of
agents it keeps one counter and one generator per agent.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict.utils import NestedKey
from torchrl.data import Bounded
from torchrl.modules import AdditiveGaussianModule

__all__ = ["PAPER_NOISE_STAGES", "NoiseSchedule", "ScheduledGaussianNoise"]

PAPER_NOISE_STAGES: tuple[tuple[int | None, float], ...] = ((50, 0.15), (50, 0.10),
                                                            (None, 0.05))
"""Paper Sec. IV-D: 15% of the control range for 50 episodes, 10% for 50, then 5%."""


@dataclass(frozen=True)
class NoiseSchedule:
    """Noise std as a fraction of the control range (``high - low``), per episode.

    Attributes:
        stages: ``(episodes, fraction)`` pairs, applied in order. ``episodes=None`` (only
            allowed on the last stage) means "for all remaining episodes"; if the last
            stage is finite, its fraction holds after it too.
    """

    stages: tuple[tuple[int | None, float], ...] = PAPER_NOISE_STAGES

    def __post_init__(self) -> None:
        stages = tuple((None if n is None else int(n), float(f)) for n, f in self.stages)
        if not stages:
            raise ValueError("NoiseSchedule needs at least one (episodes, fraction) stage")
        for i, (n, f) in enumerate(stages):
            if n is None and i != len(stages) - 1:
                raise ValueError(f"NoiseSchedule: only the last stage may have episodes=None,"
                                 f" got stages {list(self.stages)}")
            if n is not None and n < 1:
                raise ValueError(f"NoiseSchedule: stage {i} must last >= 1 episode, got {n}")
            if not f >= 0.0:
                raise ValueError(f"NoiseSchedule: stage {i} fraction must be >= 0, got {f}")
        object.__setattr__(self, "stages", stages)

    @classmethod
    def from_list(cls, stages: Iterable[Sequence[Any]]) -> NoiseSchedule:
        """Builds a schedule from JSON-style ``[[episodes, fraction], ...]``."""
        return cls(tuple((s[0], s[1]) for s in stages))

    def to_list(self) -> list[list[Any]]:
        """JSON-serialisable form (inverse of :meth:`from_list`)."""
        return [[n, f] for n, f in self.stages]

    def fraction(self, episode: int) -> float:
        """The std fraction for 0-based ``episode`` (the number of completed episodes)."""
        if episode < 0:
            raise ValueError(f"NoiseSchedule.fraction: episode must be >= 0, got {episode}")
        end = 0
        for n, f in self.stages:
            if n is None:
                return f
            end += n
            if episode < end:
                return f
        return self.stages[-1][1]

    def fractions(self, episodes: torch.Tensor) -> torch.Tensor:
        """Vectorised :meth:`fraction` for a tensor of episode indices."""
        finite = [(n, f) for n, f in self.stages if n is not None]
        bounds = torch.tensor([n for n, _ in finite], dtype=torch.long).cumsum(0)
        values = torch.tensor([f for _, f in finite] + [self.stages[-1][1]])
        return values[torch.bucketize(episodes.long(), bounds, right=True)]


class ScheduledGaussianNoise(AdditiveGaussianModule):
    """Additive Gaussian exploration whose std follows a :class:`NoiseSchedule`.

    ``action + N(0, 1) * fraction(episode) * (high - low)``, clamped to ``[low, high]``.
    Call :meth:`end_episode` when an episode of the acting agent ends (the agents do this
    from the ``done`` flags they observe).

    Args:
        action_low: Lower action bound (scalar or ``[action_dim]``).
        action_high: Upper action bound.
        action_dim: Size of the action.

    Keyword Args:
        schedule: The noise schedule (default: the paper's).
        num_agents: ``None`` for one agent (actions ``[..., action_dim]``); ``n`` for an
            ensemble whose actions are ``[n, ..., action_dim]``, each agent with its own
            episode counter and generator.
        seed: Seed of the generator(s); agent ``i`` of an ensemble uses ``seed[i]`` when a
            sequence is given, else ``seed + i``.
        action_key: The action entry to perturb.
    """

    def __init__(self, action_low: float | torch.Tensor, action_high: float | torch.Tensor,
                 action_dim: int, *, schedule: NoiseSchedule | None = None,
                 num_agents: int | None = None, seed: int | Sequence[int] = 0,
                 action_key: NestedKey = "action") -> None:
        schedule = schedule if schedule is not None else NoiseSchedule()
        low = torch.as_tensor(action_low, dtype=torch.float32).expand(action_dim).clone()
        high = torch.as_tensor(action_high, dtype=torch.float32).expand(action_dim).clone()
        if not bool((high > low).all()):
            raise ValueError(f"ScheduledGaussianNoise needs high > low, got low={low.tolist()}"
                             f", high={high.tolist()}")
        if num_agents is not None and int(num_agents) < 1:
            raise ValueError(f"ScheduledGaussianNoise num_agents must be >= 1 or None, "
                             f"got {num_agents}")
        f0 = float(schedule.fraction(0))
        super().__init__(Bounded(low, high, shape=(action_dim,)), sigma_init=f0, sigma_end=f0,
                         annealing_num_steps=1, action_key=action_key)
        self.schedule = schedule
        self.num_agents = None if num_agents is None else int(num_agents)
        shape = () if num_agents is None else (int(num_agents),)
        self.register_buffer("low", low)
        self.register_buffer("high", high)
        self.register_buffer("episode", torch.zeros(shape, dtype=torch.long))
        count = 1 if num_agents is None else int(num_agents)
        if isinstance(seed, int):
            seeds = [seed + i for i in range(count)]
        else:
            seeds = [int(s) for s in seed]
            if len(seeds) != count:
                raise ValueError(f"ScheduledGaussianNoise: {count} agents need {count} seeds,"
                                 f" got {len(seeds)}")
        self.generators = [torch.Generator().manual_seed(s) for s in seeds]
        self._update_sigma()

    # -- schedule -----------------------------------------------------------------------
    def _update_sigma(self) -> None:
        frac = self.schedule.fractions(self.episode.reshape(-1)).to(torch.float32)
        sigma = frac.unsqueeze(-1) * (self.high - self.low)
        self.sigma = sigma[0] if self.num_agents is None else sigma

    @property
    def fraction(self) -> torch.Tensor:
        """Current std fraction (scalar, or ``[num_agents]``)."""
        return self.schedule.fractions(self.episode)

    def end_episode(self, count: int | torch.Tensor = 1, *, agent: int | None = None) -> None:
        """Advances the episode counter(s) by ``count`` finished episodes.

        Args:
            count: Episodes that ended (a ``[num_agents]`` tensor for an ensemble with
                ``agent=None``).
            agent: Only this agent of an ensemble.
        """
        if agent is None:
            self.episode += torch.as_tensor(count, dtype=torch.long)
        else:
            self._check_agent(agent)
            self.episode[agent] += int(count)
        self._update_sigma()

    def set_episode(self, episode: int | torch.Tensor, *, agent: int | None = None) -> None:
        """Sets the episode counter(s) (e.g. when resuming from an outside count)."""
        if agent is None:
            self.episode.copy_(torch.as_tensor(episode, dtype=torch.long).expand_as(
                self.episode))
        else:
            self._check_agent(agent)
            self.episode[agent] = int(episode)
        self._update_sigma()

    def step(self, frames: int = 1) -> None:
        """No-op: sigma follows the episode counter (:meth:`end_episode`), not frames.

        Kept so that TorchRL trainers and hooks that call ``step(frames)`` on exploration
        modules still work; TorchRL's own loop here would be one Python iteration a frame.
        """
        return

    def _check_agent(self, agent: int) -> None:
        if self.num_agents is None:
            raise ValueError("ScheduledGaussianNoise: agent= is only valid with num_agents")
        if not 0 <= agent < self.num_agents:
            raise IndexError(f"ScheduledGaussianNoise: agent {agent} out of range "
                             f"[0, {self.num_agents})")

    # -- noise --------------------------------------------------------------------------
    def _add_noise(self, action: torch.Tensor) -> torch.Tensor:
        if self.num_agents is None:
            noise = torch.randn(action.shape, generator=self.generators[0])
            sigma = self.sigma
        else:
            if action.shape[0] != self.num_agents:
                raise ValueError(f"ScheduledGaussianNoise with {self.num_agents} agents needs"
                                 f" actions [num_agents, ..., action_dim], got "
                                 f"{tuple(action.shape)}")
            noise = torch.stack([torch.randn(action.shape[1:], generator=g)
                                 for g in self.generators])
            sigma = self.sigma.reshape(self.num_agents, *([1] * (action.ndim - 2)), -1)
        noisy = action + noise.to(action.dtype) * sigma.to(action.dtype)
        return torch.clamp(noisy, self.low.to(action.dtype), self.high.to(action.dtype))

    # -- checkpoint ---------------------------------------------------------------------
    def get_extra_state(self) -> dict[str, Any]:
        return {"rng": [g.get_state() for g in self.generators]}

    def set_extra_state(self, state: dict[str, Any]) -> None:
        states = state["rng"]
        if len(states) != len(self.generators):
            raise ValueError(f"ScheduledGaussianNoise state has {len(states)} generators, "
                             f"this module has {len(self.generators)}")
        for g, s in zip(self.generators, states, strict=True):
            g.set_state(s)

    def _load_from_state_dict(self, *args: Any, **kwargs: Any) -> None:
        super()._load_from_state_dict(*args, **kwargs)
        self._update_sigma()
