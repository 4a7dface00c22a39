"""The paper's actor, critic and DDPG loss for n agents at once, on stacked parameters.

Why by hand: TorchRL's :class:`~torchrl.objectives.DDPGLoss` does not run over an
:class:`~tensordict.nn.EnsembleModule` (tried with torchrl 0.15: ``loss_value`` reads the
critic's output from its input copy, which ``EnsembleModule`` does not write, and fails
with ``AttributeError: 'NoneType' object has no attribute 'squeeze'``), and
``torch.vmap(functional_call)`` over the modules was slower than batched matrix
products, as were n separate TorchRL ``DDPGLoss`` agents (docs/agents.md, "Speed"). So
this module evaluates :class:`~mmprl_rl.networks.ActorNet` /
:class:`~mmprl_rl.networks.CriticNet` with one ``baddbmm`` per layer on weights stacked
along a leading agent dimension, and computes the same losses as ``DDPGLoss(actor, critic,
delay_actor=True, delay_value=True)`` with a TD(0) estimator:

* ``y = r + gamma * (1 - terminated) * Q_target(s', mu_target(s'))`` (no gradient),
* ``loss_value = mean_batch (Q(s, a) - y)^2``,
* ``loss_actor = -mean_batch Q_detached(s, mu(s))`` (the critic's parameters detached).

``tests/test_agents.py`` checks values and gradients against TorchRL's DDPGLoss per agent.

TD3 (Fujimoto et al. 2018) uses the same pieces with twin critics: :func:`td3_target` is
``r + gamma (1 - terminated) min_j Q_j'(s', clip(mu'(s') + eps, low, high))`` with the
clipped smoothing noise ``eps`` given by the caller, :func:`critic_loss` sums the twins'
MSEs and :func:`actor_loss` follows the first critic, as TorchRL's ``TD3Loss`` does
(tests/test_agents_td3.py).
The layer walk reads the module structure from :mod:`mmprl_rl.networks` (the Sequential
bodies), so it follows changes to layer sizes; a new kind of layer raises ``TypeError``.

Parameters are flat ``dict[str, Tensor]`` keyed like ``module.named_parameters()`` (e.g.
``"body.0.weight"``), each with a leading agent dimension ``n``, and with every Linear
weight stored TRANSPOSED, ``[n, in, out]`` (the "compute layout"): then the forward is one
``baddbmm`` on contiguous operands and the weight gradient ``x^T g`` arrives contiguous
(with ``[n, out, in]`` weights seen through a transpose, autograd spent more time copying
gradients into the parameters' layout than multiplying). :func:`to_compute_layout` and
:func:`to_module_layout` convert.  Inputs are ``[n, B, features]``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from mmprl_rl.networks import ActorNet, CriticNet, NetworkConfig

__all__ = ["BatchedActor", "BatchedCritic", "actor_loss", "critic_loss", "ddpg_losses",
           "flat_params", "is_linear_weight", "params_tensordict", "td0_target", "td3_target",
           "to_compute_layout", "to_module_layout"]

Params = Mapping[str, torch.Tensor]


def _linear(x: torch.Tensor, weight_t: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``x @ W^T + b`` per agent: x ``[n, B, in]``, W^T ``[n, in, out]``, b ``[n, out]``.

    A one-output layer (the critic's head) is a product and a sum instead: with a single
    agent, ``baddbmm`` to one column takes another BLAS path (a matrix-vector product)
    whose rounding differs from the batched one, which would make an agent's learning
    depend on how many agents share its process (tests/test_agents.py).
    """
    if weight_t.shape[-1] == 1:
        return (x * weight_t.transpose(-1, -2)).sum(-1, keepdim=True) + bias.unsqueeze(-2)
    return torch.baddbmm(bias.unsqueeze(-2), x, weight_t)


def is_linear_weight(name: str, value: torch.Tensor) -> bool:
    """Whether a flat parameter entry is a Linear weight (stored transposed)."""
    return name.endswith(".weight") and value.ndim == 3


def to_compute_layout(params: Params) -> dict[str, torch.Tensor]:
    """``[n, out, in]`` module-layout weights -> ``[n, in, out]`` contiguous copies."""
    return {k: (v.transpose(-1, -2).contiguous() if is_linear_weight(k, v) else v)
            for k, v in params.items()}


def to_module_layout(params: Params) -> dict[str, torch.Tensor]:
    """Views of compute-layout params in the module layout (``[n, out, in]`` weights)."""
    return {k: (v.transpose(-1, -2) if is_linear_weight(k, v) else v)
            for k, v in params.items()}


def flat_params(td: TensorDictBase) -> dict[str, torch.Tensor]:
    """``{"body.0.weight": tensor}`` view of stacked ``from_module`` TensorDicts of
    TensorDictModules (the ``"module"`` prefix dropped; the same tensors, module layout)."""
    return {".".join(key[1:]): td.get(key) for key in td.keys(True, True)}


def params_tensordict(compute: Params, n: int) -> TensorDict:
    """The ``from_module`` layout (``[n, out, in]`` weights) as views of compute tensors:
    the inverse of ``to_compute_layout(flat_params(td))``."""
    views = to_module_layout(compute)
    return TensorDict({("module", *k.split(".")): v for k, v in views.items()},
                      batch_size=[n])


def _compile_sequential(seq: nn.Sequential, prefix: str
                        ) -> list[tuple[str, str | None]]:
    program: list[tuple[str, str | None]] = []
    for name, layer in seq.named_children():
        if isinstance(layer, nn.Linear):
            program.append(("linear", f"{prefix}.{name}"))
        elif isinstance(layer, nn.ReLU):
            program.append(("relu", None))
        elif isinstance(layer, nn.Tanh):
            program.append(("tanh", None))
        else:
            raise TypeError(f"batched networks support Linear, ReLU and Tanh layers; got "
                            f"{type(layer).__name__} at {prefix}.{name}")
    return program


def _run(program: list[tuple[str, str | None]], params: Params, x: torch.Tensor
         ) -> torch.Tensor:
    for op, name in program:
        if op == "linear":
            x = _linear(x, params[f"{name}.weight"], params[f"{name}.bias"])
        elif op == "relu":
            x = torch.relu(x)
        else:
            x = torch.tanh(x)
    return x


class BatchedActor:
    """:class:`~mmprl_rl.networks.ActorNet` for n agents: ``obs [n, B, o] -> [n, B, a]``.

    Args:
        network_config: The sizes (the layer walk is read from an ``ActorNet`` of them).
    """

    def __init__(self, network_config: NetworkConfig) -> None:
        with torch.device("meta"):
            template = ActorNet(network_config)
        self.program = _compile_sequential(template.body, "body")

    @classmethod
    def of(cls, actor: ActorNet) -> BatchedActor:
        """The batched form of an existing actor's architecture (its parameters are not
        used)."""
        batched = cls.__new__(cls)
        batched.program = _compile_sequential(actor.body, "body")
        return batched

    def __call__(self, params: Params, obs: torch.Tensor) -> torch.Tensor:
        # ActorNet.forward: body(obs) * action_scale + action_bias (per-agent scalars)
        out = _run(self.program, params, obs)
        shape = (-1,) + (1,) * (out.ndim - 1)
        return out * params["action_scale"].reshape(shape) + params[
            "action_bias"].reshape(shape)


class BatchedCritic:
    """:class:`~mmprl_rl.networks.CriticNet` for n agents: ``(s, a) -> Q [n, B, 1]``."""

    def __init__(self, network_config: NetworkConfig) -> None:
        with torch.device("meta"):
            template = CriticNet(network_config)
        self.program = _compile_sequential(template.head, "head")

    def __call__(self, params: Params, obs: torch.Tensor, action: torch.Tensor
                 ) -> torch.Tensor:
        # CriticNet.forward: head(cat(obs_branch(obs), action_branch(action)))
        joined = torch.cat([
            _linear(obs, params["obs_branch.weight"], params["obs_branch.bias"]),
            _linear(action, params["action_branch.weight"], params["action_branch.bias"]),
        ], dim=-1)
        return _run(self.program, params, joined)


Actor = Callable[[Params, torch.Tensor], torch.Tensor]
Critic = Callable[[Params, torch.Tensor, torch.Tensor], torch.Tensor]


def _bootstrap(next_value: torch.Tensor, *, reward: torch.Tensor, terminated: torch.Tensor,
               gamma: float) -> torch.Tensor:
    # the same expression as torchrl's td0_return_estimate
    not_terminated = (~terminated.squeeze(-1)).int()
    return reward.squeeze(-1) + gamma * not_terminated * next_value


@torch.no_grad()
def td0_target(actor: Actor, critic: Critic, target_actor_params: Params,
               target_critic_params: Params, *, next_obs: torch.Tensor, reward: torch.Tensor,
               terminated: torch.Tensor, gamma: float) -> torch.Tensor:
    """TD(0) target ``r + gamma (1 - terminated) Q'(s', mu'(s'))``, shape ``[n, B]``.

    ``reward`` and ``terminated`` are ``[n, B, 1]`` as TorchRL stores them.
    """
    next_value = critic(target_critic_params, next_obs,
                        actor(target_actor_params, next_obs)).squeeze(-1)
    return _bootstrap(next_value, reward=reward, terminated=terminated, gamma=gamma)


@torch.no_grad()
def td3_target(actor: Actor, critic: Critic, target_actor_params: Params,
               target_critic_params: Sequence[Params], *, next_obs: torch.Tensor,
               reward: torch.Tensor, terminated: torch.Tensor, gamma: float,
               smoothing_noise: torch.Tensor, action_low: float, action_high: float
               ) -> torch.Tensor:
    """TD3's target ``r + gamma (1 - terminated) min_j Q_j'(s', a')``, shape ``[n, B]``.

    ``a' = clip(mu'(s') + smoothing_noise, action_low, action_high)`` (target policy
    smoothing; the noise ``[n, B, action_dim]`` is already clipped, as TorchRL's
    ``TD3Loss`` clips it before adding it), and the minimum is over the target critics.
    """
    next_action = (actor(target_actor_params, next_obs) + smoothing_noise).clamp(
        action_low, action_high)
    next_values = [critic(p, next_obs, next_action).squeeze(-1) for p in target_critic_params]
    next_value = torch.stack(next_values).min(0).values
    return _bootstrap(next_value, reward=reward, terminated=terminated, gamma=gamma)


def critic_loss(critic: Critic, critic_params: Sequence[Params], *, obs: torch.Tensor,
                action: torch.Tensor, target: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-agent critic loss and mean prediction, each ``[n]``.

    The loss is ``sum_j mean_batch (Q_j(s, a) - target)^2`` over the critics given (one
    for DDPG, the twins for TD3); the prediction is the first critic's.
    """
    preds = [critic(p, obs, action).squeeze(-1) for p in critic_params]
    loss_value = functools.reduce(torch.add, [(p - target).pow(2).mean(-1) for p in preds])
    return loss_value, preds[0].detach().mean(-1)


def actor_loss(actor: Actor, critic: Critic, actor_params: Params, critic_params: Params, *,
               obs: torch.Tensor) -> torch.Tensor:
    """Per-agent ``-mean_batch Q(s, mu(s))`` (``[n]``), the critic's parameters detached."""
    detached = {k: v.detach() for k, v in critic_params.items()}
    return -critic(detached, obs, actor(actor_params, obs)).squeeze(-1).mean(-1)


def ddpg_losses(actor: Actor, critic: Critic, actor_params: Params, critic_params: Params, *,
                obs: torch.Tensor, action: torch.Tensor, target: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-agent DDPG losses, each ``[n]``: ``(loss_actor, loss_value, pred_value_mean)``.

    Args:
        actor, critic: :class:`BatchedActor` / :class:`BatchedCritic` (or equivalents).
        actor_params, critic_params: Stacked online parameters.
        obs: ``[n, B, obs_dim]``; action: ``[n, B, action_dim]``.
        target: The TD target ``[n, B]`` (:func:`td0_target`).
    """
    loss_value, pred = critic_loss(critic, [critic_params], obs=obs, action=action,
                                   target=target)
    return actor_loss(actor, critic, actor_params, critic_params, obs=obs), loss_value, pred
