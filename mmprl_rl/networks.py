"""Actor and critic networks of the paper (Sec. IV-D) as TorchRL modules.

Actor: an MLP with ReLU hidden layers and a tanh output, scaled affinely to the action
bounds. Critic: the observation and the action each go through one linear layer (300/100
units for the hexapod, 48/16 for Walker2D), the two are concatenated, passed through ReLU
and an MLP (400-200 / 64-32) to one Q value.

Deviation from the paper's text, on purpose: the paper says "a hyperbolic tangent is used
for the final layer" of all networks. A tanh on the critic's output would bound Q to
[-1, 1], while the discounted returns of both robots are in the tens to hundreds, so the
critic's output layer is linear here (docs/design.md).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import ValueOperator

from mmprl_rl.config import Config

__all__ = [
    "ActorNet",
    "CriticNet",
    "NetworkConfig",
    "NetworkSizes",
    "actor_from_params",
    "build_actor",
    "build_critic",
    "critic_from_params",
    "domain_network",
    "parameter_keys",
    "run_network",
    "snapshot_template",
]


@dataclass(frozen=True)
class NetworkConfig:
    """Sizes of the actor and critic (paper Sec. IV-D).

    Attributes:
        obs_dim: Observation size.
        action_dim: Action size.
        action_low: Lower action bound (scalar, the same for every entry).
        action_high: Upper action bound.
        actor_hidden: Hidden layer sizes of the actor MLP.
        critic_obs_units: Units of the critic's observation branch.
        critic_action_units: Units of the critic's action branch.
        critic_hidden: Hidden sizes of the critic MLP after the concatenation.
    """

    obs_dim: int
    action_dim: int
    action_low: float = -1.0
    action_high: float = 1.0
    actor_hidden: tuple[int, ...] = (40, 40, 20)
    critic_obs_units: int = 48
    critic_action_units: int = 16
    critic_hidden: tuple[int, ...] = field(default=(64, 32))

    def __post_init__(self) -> None:
        for name in ("actor_hidden", "critic_hidden"):  # lists (JSON, configs) -> tuples
            object.__setattr__(self, name, tuple(getattr(self, name)))
        for name in ("obs_dim", "action_dim", "critic_obs_units", "critic_action_units"):
            value = getattr(self, name)
            if int(value) < 1:
                raise ValueError(f"NetworkConfig.{name} must be >= 1, got {value}")
        for name in ("actor_hidden", "critic_hidden"):
            sizes = getattr(self, name)
            if any(int(s) < 1 for s in sizes):
                raise ValueError(f"NetworkConfig.{name} sizes must be >= 1, got {sizes}")
        if not self.action_high > self.action_low:
            raise ValueError(f"NetworkConfig needs action_high > action_low, got "
                             f"[{self.action_low}, {self.action_high}]")

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form (stored with archives and checkpoints)."""
        data = asdict(self)
        data["actor_hidden"] = list(self.actor_hidden)
        data["critic_hidden"] = list(self.critic_hidden)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> NetworkConfig:
        """Inverse of :meth:`to_dict`."""
        return cls(**data)


@dataclass(frozen=True)
class NetworkSizes(Config):
    """A run's changes to its domain's network sizes (None: the domain's own).

    The paper fixes the sizes per robot (Sec. IV-D; each domain's ``NETWORK``); a run may
    change the hidden layers (``RunConfig.network``, e.g. ``--set
    network.critic_hidden=[256,256]``). Observation and action sizes and bounds stay the
    domain's. The map stores the resulting :class:`NetworkConfig`, so a map made with
    other sizes loads as any other.

    Attributes:
        actor_hidden: Hidden layer sizes of the actor.
        critic_obs_units: Units of the critic's observation branch.
        critic_action_units: Units of the critic's action branch.
        critic_hidden: Hidden sizes of the critic after the concatenation.
    """

    actor_hidden: tuple[int, ...] | None = None
    critic_obs_units: int | None = None
    critic_action_units: int | None = None
    critic_hidden: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            sizes = value if isinstance(value, (list, tuple)) else (value,)
            if value is not None and (not sizes or any(int(s) < 1 for s in sizes)):
                raise ValueError(f"network.{name} must be sizes >= 1 (or null for the "
                                 f"domain's), got {value}")

    def apply(self, base: NetworkConfig) -> NetworkConfig:
        """``base`` with the sizes that are set here (checked by :class:`NetworkConfig`)."""
        changes = {k: v for k, v in asdict(self).items() if v is not None}
        return dataclasses.replace(base, **changes) if changes else base


def run_network(run: Any) -> NetworkConfig:
    """The networks of a :class:`~mmprl_rl.qd.RunConfig`: its domain's
    (:func:`domain_network`) with ``run.network`` applied."""
    return run.network.apply(domain_network(run.domain))


def domain_network(domain: str) -> NetworkConfig:
    """The paper's networks for a domain (Sec. IV-D): ``NetworkConfig(**module.NETWORK)``.

    Network sizes are facts about each robot, so each domain module defines its own
    ``NETWORK`` dict with :class:`NetworkConfig`'s field names.

    Raises:
        ValueError: ``domain`` is not a registered domain.
    """
    from domains.common import load_domain  # envs imports the domains, which import torch

    return NetworkConfig(**load_domain(domain).NETWORK)


def _mlp(sizes: Sequence[int]) -> list[nn.Module]:
    layers: list[nn.Module] = []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
        layers += [nn.Linear(fan_in, fan_out), nn.ReLU()]
    return layers


class ActorNet(nn.Module):
    """Deterministic policy mu(s): ReLU MLP, tanh output scaled to the action bounds."""

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        sizes = (config.obs_dim, *config.actor_hidden)
        self.body = nn.Sequential(*_mlp(sizes), nn.Linear(sizes[-1], config.action_dim),
                                  nn.Tanh())
        half = (config.action_high - config.action_low) / 2.0
        self.register_buffer("action_scale", torch.tensor(half), persistent=False)
        self.register_buffer("action_bias", torch.tensor(config.action_low + half),
                             persistent=False)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.body(observation) * self.action_scale + self.action_bias


class CriticNet(nn.Module):
    """Q(s, a): two input branches, concatenated, then a ReLU MLP to one linear output."""

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        self.obs_branch = nn.Linear(config.obs_dim, config.critic_obs_units)
        self.action_branch = nn.Linear(config.action_dim, config.critic_action_units)
        sizes = (config.critic_obs_units + config.critic_action_units, *config.critic_hidden)
        self.head = nn.Sequential(nn.ReLU(), *_mlp(sizes), nn.Linear(sizes[-1], 1))

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        joined = torch.cat([self.obs_branch(observation), self.action_branch(action)], dim=-1)
        return self.head(joined)


def build_actor(config: NetworkConfig, *, observation_key: str = "observation",
                action_key: str = "action") -> TensorDictModule:
    """Returns the actor as a TensorDictModule reading ``observation`` writing ``action``."""
    return TensorDictModule(ActorNet(config), in_keys=[observation_key], out_keys=[action_key])


def build_critic(config: NetworkConfig, *, observation_key: str = "observation",
                 action_key: str = "action") -> ValueOperator:
    """Returns the critic as a ValueOperator writing ``state_action_value``."""
    return ValueOperator(CriticNet(config), in_keys=[observation_key, action_key],
                         out_keys=["state_action_value"])


def snapshot_template(config: NetworkConfig, *, parts: Sequence[str] = ("actor", "critic")
                      ) -> TensorDict:
    """A detached snapshot ``{"actor": ..., "critic": ...}`` of freshly built networks.

    Its structure (keys, shapes, dtypes) is what a map stores per elite (paper
    Algorithm 1 keeps the actor and the critic; ``parts=("actor",)`` is the map a robot
    needs, without critics); the values are a fresh initialisation.
    """
    built = {"actor": lambda: build_actor(config), "critic": lambda: build_critic(config)}
    return TensorDict({part: TensorDict.from_module(built[part]()) for part in parts},
                      batch_size=[]).detach().clone()


def _load_params(module: nn.Module, params: TensorDictBase, what: str) -> None:
    expected = TensorDict.from_module(module)
    want = {k: (v.shape, v.dtype) for k, v in expected.items(True, True)}
    got = {k: (v.shape, v.dtype) for k, v in params.items(True, True)}
    if got != want:
        differ = [k for k in set(want) & set(got) if want[k] != got[k]]
        raise ValueError(f"{what} parameters do not fit the networks of this NetworkConfig: "
                         f"missing {sorted(set(want) - set(got), key=str)}, unexpected "
                         f"{sorted(set(got) - set(want), key=str)}, other shape or dtype "
                         f"{sorted(differ, key=str)}")
    params.to_module(module, inplace=True)


def actor_from_params(config: NetworkConfig, params: TensorDictBase, **kwargs: Any
                      ) -> TensorDictModule:
    """A ready actor (:func:`build_actor`, eval mode) holding ``params``.

    Args:
        config: The networks' sizes (e.g. ``archive.network_config``).
        params: ``TensorDict.from_module(actor)`` of an actor of ``config``, e.g. an
            elite's ``snapshot["actor"]``.
        **kwargs: Passed to :func:`build_actor`.

    Raises:
        ValueError: ``params`` does not have exactly the actor's keys, shapes and dtypes.
    """
    actor = build_actor(config, **kwargs)
    _load_params(actor, params, "actor")
    return actor.eval()


def critic_from_params(config: NetworkConfig, params: TensorDictBase, **kwargs: Any
                       ) -> ValueOperator:
    """A ready critic (:func:`build_critic`, eval mode) holding ``params`` (an elite's
    ``snapshot["critic"]``); see :func:`actor_from_params`."""
    critic = build_critic(config, **kwargs)
    _load_params(critic, params, "critic")
    return critic.eval()


def parameter_keys(actor: torch.nn.Module) -> list[tuple[str, ...]]:
    """Nested keys (``TensorDict.from_module`` layout) of the actor's trainable parameters.

    Buffers (the action scale and bias) are not policy parameters: no variation operator
    samples or perturbs them.
    """
    return [tuple(name.split(".")) for name, _ in actor.named_parameters()]
