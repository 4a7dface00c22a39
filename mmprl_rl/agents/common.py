"""What every DDPG learner here shares: seeds, initial networks and the transition format.

The batched learner (:class:`~mmprl_rl.agents.DDPGEnsemble`) and the one-agent TorchRL
reference it is tested against (``tests/reference_ddpg.py``) both use these, so that an
agent built from the same seed starts from the same networks, draws the same replay
batches and stores the same transitions either way (paper Sec. IV-D).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule

from mmprl_rl.networks import NetworkConfig, build_actor, build_critic

__all__ = ["TRANSITION_KEYS", "agent_seeds", "check_same_structure", "check_transitions",
           "init_critic", "init_networks", "sample_chunk_updates"]

TRANSITION_KEYS: tuple[Any, ...] = ("observation", "action", ("next", "observation"),
                                    ("next", "reward"), ("next", "done"),
                                    ("next", "terminated"))
"""The entries of a transition the agents store and learn from."""

_MAX_SAMPLE_CHUNK = 1 << 15  # transitions gathered from one buffer at once


def sample_chunk_updates(batch_size: int) -> int:
    """Updates whose batches are drawn from a buffer in one call (bounds memory).

    Every learner draws its block in chunks of this many updates, so that learners fed
    the same transitions consume their replay generators identically.
    """
    return max(1, _MAX_SAMPLE_CHUNK // batch_size)


def agent_seeds(seed: int) -> dict[str, int]:
    """The seeds one agent derives from its ``seed``.

    ``"networks"`` (actor and critic), ``"replay"``, ``"noise"`` (exploration), and TD3's
    ``"critic2"`` (its second critic) and ``"target_noise"`` (target policy smoothing).
    The first three are the same words of the seed sequence whether or not the TD3 ones
    are drawn, so a DDPG agent's streams do not depend on TD3's existence.
    """
    words = np.random.SeedSequence(seed).generate_state(5, dtype=np.uint32)
    return {name: int(w) for name, w in zip(
        ("networks", "replay", "noise", "critic2", "target_noise"), words, strict=True)}


def init_networks(network_config: NetworkConfig, seed: int) -> tuple[TensorDictModule,
                                                                     TensorDictModule]:
    """Builds actor and critic with parameters drawn from ``seed`` (global RNG untouched)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        actor = build_actor(network_config)
        critic = build_critic(network_config)
    return actor, critic


def init_critic(network_config: NetworkConfig, seed: int) -> TensorDictModule:
    """Builds one critic with parameters drawn from ``seed`` (TD3's second critic)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build_critic(network_config)


def check_transitions(transitions: TensorDictBase, *, what: str = "transitions"
                      ) -> TensorDictBase:
    """Selects :data:`TRANSITION_KEYS` from a 1-D, time-ordered batch of transitions.

    Raises:
        ValueError: ``transitions`` is not one stream of shape ``[T]`` (or ``[1, T]``).
        KeyError: An entry of :data:`TRANSITION_KEYS` is missing.
    """
    if transitions.ndim == 2 and transitions.shape[0] == 1:
        transitions = transitions[0]
    if transitions.ndim != 1:
        raise ValueError(f"{what} must be one time-ordered stream of shape [T] (one env), got"
                         f" batch size {tuple(transitions.batch_size)}")
    missing = [k for k in TRANSITION_KEYS if k not in transitions.keys(True)]
    if missing:
        raise KeyError(f"{what} lack the entries {missing}; needed: {list(TRANSITION_KEYS)}")
    return transitions.select(*TRANSITION_KEYS)


def check_same_structure(live: TensorDictBase, source: TensorDictBase, name: str) -> None:
    """Checks that ``source`` has the entries and shapes of ``live`` (loading elites).

    Raises:
        KeyError: The entries differ (the message lists both sets).
        ValueError: An entry has another shape (e.g. an elite of another robot).
    """
    live_keys = set(live.keys(True, True))
    source_keys = set(source.keys(True, True))
    if live_keys != source_keys:
        raise KeyError(f"snapshot {name!r} has entries {sorted(map(str, source_keys))}, the "
                       f"agent's {name} has {sorted(map(str, live_keys))}")
    for key in live_keys:
        if live[key].shape != source[key].shape:
            raise ValueError(f"snapshot {name!r} entry {key} has shape "
                             f"{tuple(source[key].shape)}, the agent's has "
                             f"{tuple(live[key].shape)}")
