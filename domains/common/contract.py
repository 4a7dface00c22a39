"""The domain contract: what a robot module gives the library (paper Sec. IV-A, IV-B).

A domain is one module in the shape of a dm_control suite domain (``docs/domains.md``):
``load`` builds a ``dm_control.rl.control.Environment`` of a task in a scenario, ``SUITE``
holds the task constructors, ``SCENARIOS`` parses the scenario names of the paper,
``DESCRIPTOR_SPACE`` and ``raw_descriptor`` define the behaviour descriptor,
``EPISODE_STEPS`` the episode length and ``NETWORK`` the paper's actor and critic sizes;
an optional ``batched_task`` steps many simulations at once (:mod:`domains.common.batched`).
:class:`Domain` states this as a runtime-checkable ``typing.Protocol``;
:func:`check_domain` refuses a module that breaks it, naming what is wrong.

This module depends on nothing of ``mmprl_rl``: the library depends on the domains, not
the reverse.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np
from dm_control.rl import control

from domains.common.descriptors import DescriptorSpace
from domains.common.scenarios import Scenario, ScenarioRegistry

__all__ = [
    "MEMBERS",
    "NETWORK_FIELDS",
    "Domain",
    "DomainContractError",
    "check_domain",
    "contract_problems",
]

NETWORK_FIELDS = ("obs_dim", "action_dim", "action_low", "action_high", "actor_hidden",
                  "critic_obs_units", "critic_action_units", "critic_hidden")
"""Keys of a domain's ``NETWORK`` dict: the fields of ``mmprl_rl.networks.NetworkConfig``."""


@runtime_checkable
class Domain(Protocol):
    """A domain module (dm_control suite shape); ``isinstance(module, Domain)`` checks
    that every member is present, :func:`check_domain` also checks their types.

    Attributes:
        SUITE: Task name -> constructor ``f(*, scenario, random, environment_kwargs,
            **task_kwargs) -> control.Environment`` (a ``dm_control.utils.containers
            .TaggedTasks``); the first task is the default of ``load``.
        SCENARIOS: The registry of the domain's scenario names (paper Sec. IV-B).
        DESCRIPTOR_SPACE: Bounds and quantisation of :meth:`raw_descriptor`'s output.
        EPISODE_STEPS: Control steps of one episode.
        NETWORK: The paper's actor and critic sizes for this robot (Sec. IV-D), a plain
            dict with exactly the keys :data:`NETWORK_FIELDS`.
    """

    SUITE: Mapping[str, Callable[..., control.Environment]]
    SCENARIOS: ScenarioRegistry
    DESCRIPTOR_SPACE: DescriptorSpace
    EPISODE_STEPS: int
    NETWORK: Mapping[str, Any]

    def load(self, task_name: str = ..., *, scenario: str | Scenario = "N",
             random: int | np.random.RandomState | None = None,
             environment_kwargs: Mapping[str, Any] | None = None,
             **task_kwargs: Any) -> control.Environment:
        """Builds the environment of a task of ``SUITE`` in a scenario.

        Every environment's observation is a dict with ``observation`` (the policy input),
        ``behavior`` (one row of :meth:`raw_descriptor`'s input) and ``x_position`` (the
        forward position, shape ``(1,)``). The scenario is parsed once (a
        :class:`~domains.common.scenarios.Scenario` object is used as given); ``random``
        seeds the task's ``RandomState``.
        """

    def raw_descriptor(self, behavior: np.ndarray) -> np.ndarray:
        """The raw behaviour descriptor of one episode from its ``(T, k)`` stack of
        ``behavior`` rows (the states after each of its T control steps)."""


MEMBERS: tuple[str, ...] = (*Domain.__annotations__, "load", "raw_descriptor")
"""Every member a domain module must have, in the order of :class:`Domain`."""


class DomainContractError(TypeError):
    """A module that does not follow the domain contract."""


def contract_problems(module: Any) -> list[str]:
    """What a module lacks or has of the wrong kind, one short phrase each (empty: none).

    Args:
        module: A module (or any object) meant to be a domain.
    """
    missing = [name for name in MEMBERS if not hasattr(module, name)]
    problems = [f"missing {', '.join(missing)}"] if missing else []
    get = {name: getattr(module, name) for name in MEMBERS if name not in missing}

    def wrong(name: str, expected: str) -> None:
        problems.append(f"{name} is {type(get[name]).__name__}, not {expected}")

    for name in ("load", "raw_descriptor"):
        if name in get and not callable(get[name]):
            wrong(name, "callable")
    batched = getattr(module, "batched_task", None)
    if batched is not None and not callable(batched):
        problems.append(f"batched_task is {type(batched).__name__}, not callable "
                        f"(it is optional: docs/domains.md)")
    if "SUITE" in get:
        suite = get["SUITE"]
        if not isinstance(suite, Mapping) or not suite:
            wrong("SUITE", "a non-empty mapping of task constructors")
        elif not all(callable(task) for task in suite.values()):
            problems.append("SUITE has a task that is not callable")
    if "SCENARIOS" in get and not isinstance(get["SCENARIOS"], ScenarioRegistry):
        wrong("SCENARIOS", "a ScenarioRegistry")
    if "DESCRIPTOR_SPACE" in get and not isinstance(get["DESCRIPTOR_SPACE"], DescriptorSpace):
        wrong("DESCRIPTOR_SPACE", "a DescriptorSpace")
    if "EPISODE_STEPS" in get:
        steps = get["EPISODE_STEPS"]
        if isinstance(steps, bool) or not isinstance(steps, int | np.integer) or steps < 1:
            problems.append(f"EPISODE_STEPS is {steps!r}, not an int >= 1")
    if "NETWORK" in get:
        network = get["NETWORK"]
        if not isinstance(network, Mapping):
            wrong("NETWORK", "a dict")
        else:
            absent = [k for k in NETWORK_FIELDS if k not in network]
            extra = sorted(str(k) for k in network if k not in NETWORK_FIELDS)
            if absent:
                problems.append(f"NETWORK lacks {', '.join(absent)}")
            if extra:
                problems.append(f"NETWORK has unknown keys {', '.join(extra)}")
    return problems


def check_domain(module: Any, *, name: str | None = None) -> None:
    """Refuses a module that does not follow the domain contract.

    Args:
        module: The module meant to be a domain.
        name: Its domain name, for the message (default: the module's ``__name__``).

    Raises:
        DomainContractError: One line naming every missing or ill-typed member, e.g.
            ``domain 'cheetah' (module my_cheetah) breaks the domain contract
            (docs/domains.md): missing NETWORK, raw_descriptor``.
    """
    problems = contract_problems(module)
    if problems:
        module_name = getattr(module, "__name__", type(module).__name__)
        who = f"domain {name!r} (module {module_name})" if name else f"module {module_name}"
        raise DomainContractError(f"{who} breaks the domain contract (docs/domains.md): "
                                  + "; ".join(problems))
