"""The paper's exploration noise: Gaussian, std a scheduled share of the control range.

Paper Sec. IV-D: "for the first 50 episodes we add zero-mean Gaussian noise to the actions
with 15% of the control range as standard deviation. As for the next 50 episodes we reduce
the standard deviation to 10% of the control range. Finally, we further reduce the
standard deviation to 5% of the control range for the remaining episodes."

:class:`NoiseSchedule` is that rule as data (a list of ``(episodes, fraction)`` stages);
:class:`ScheduledGaussianNoise` applies it as a TensorDict module that perturbs actions
only under TorchRL's ``ExplorationType.RANDOM`` (e.g. inside a collector) and leaves them
alone under ``DETERMINISTIC``. Its std follows an episode counter, and it draws from its
own ``torch.Generator`` so that its draws, like its episode counter, are part of its
``state_dict`` (bit-exact checkpoints). For an ensemble of agents it keeps one counter and
one generator per agent.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.utils import ExplorationType, exploration_type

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


class ScheduledGaussianNoise(TensorDictModuleBase):
    """Additive Gaussian exploration whose std follows a :class:`NoiseSchedule`.

    ``action + N(0, 1) * fraction(episode) * (high - low)``, clamped to ``[low, high]``.
    As a TensorDict module it reads and writes ``action_key``, adding noise only when
    :func:`torchrl.envs.utils.exploration_type` is ``RANDOM`` or unset (as TorchRL's own
    exploration modules do); :meth:`perturb` adds it to a plain tensor. Call
    :meth:`end_episode` when an episode of the acting agent ends (the agents do this from
    the ``done`` flags they observe).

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

    Attributes:
        sigma: The current std per action dimension (``[action_dim]``, or
            ``[num_agents, action_dim]``).
    """

    def __init__(self, action_low: float | torch.Tensor, action_high: float | torch.Tensor,
                 action_dim: int, *, schedule: NoiseSchedule | None = None,
                 num_agents: int | None = None, seed: int | Sequence[int] = 0,
                 action_key: NestedKey = "action") -> None:
        super().__init__()
        low = torch.as_tensor(action_low, dtype=torch.float32).expand(action_dim).clone()
        high = torch.as_tensor(action_high, dtype=torch.float32).expand(action_dim).clone()
        if not bool((high > low).all()):
            raise ValueError(f"ScheduledGaussianNoise needs high > low, got low={low.tolist()}"
                             f", high={high.tolist()}")
        if num_agents is not None and int(num_agents) < 1:
            raise ValueError(f"ScheduledGaussianNoise num_agents must be >= 1 or None, "
                             f"got {num_agents}")
        self.in_keys = [action_key]
        self.out_keys = [action_key]
        self.action_key = action_key
        self.schedule = schedule if schedule is not None else NoiseSchedule()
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
        self.register_load_state_dict_post_hook(_after_load)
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

    def _check_agent(self, agent: int) -> None:
        if self.num_agents is None:
            raise ValueError("ScheduledGaussianNoise: agent= is only valid with num_agents")
        if not 0 <= agent < self.num_agents:
            raise IndexError(f"ScheduledGaussianNoise: agent {agent} out of range "
                             f"[0, {self.num_agents})")

    # -- noise --------------------------------------------------------------------------
    def perturb(self, action: torch.Tensor) -> torch.Tensor:
        """``action`` plus this step's noise, clamped to the bounds (whatever the mode).

        Args:
            action: ``[..., action_dim]``, or ``[num_agents, ..., action_dim]`` for an
                ensemble (agent ``i`` draws from its own generator).
        """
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

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Perturbs ``tensordict[action_key]`` in place under ``RANDOM`` (or no) mode."""
        if exploration_type() in (ExplorationType.RANDOM, None):
            tensordict.set(self.action_key, self.perturb(tensordict.get(self.action_key)))
        return tensordict

    # -- checkpoint ---------------------------------------------------------------------
    def get_extra_state(self) -> dict[str, Any]:
        """The generator states (saved in ``state_dict`` beside the episode counters)."""
        return {"rng": [g.get_state() for g in self.generators]}

    def set_extra_state(self, state: dict[str, Any]) -> None:
        """Restores :meth:`get_extra_state`."""
        states = state["rng"]
        if len(states) != len(self.generators):
            raise ValueError(f"ScheduledGaussianNoise state has {len(states)} generators, "
                             f"this module has {len(self.generators)}")
        for g, s in zip(self.generators, states, strict=True):
            g.set_state(s)


def _after_load(module: nn.Module, incompatible_keys: Any) -> None:
    """``load_state_dict`` post-hook: the std follows the loaded episode counters."""
    module._update_sigma()
