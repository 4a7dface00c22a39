"""Which domains there are: the registry of domain modules by name.

A domain is an MJCF model and one module that follows the domain contract
(:mod:`domains.common.contract`, docs/domains.md); the library, its recipes and a user's
code look domains up here by the name a run's configuration holds.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from domains.common.contract import check_domain

__all__ = ["DOMAINS", "load_domain", "register_domain"]

DOMAINS: dict[str, str] = {"walker2d": "domains.walker2d", "hexapod": "domains.hexapod"}
"""Domain name -> import path of a module that follows the domain contract
(:class:`domains.common.contract.Domain`, docs/domains.md)."""


def register_domain(name: str, module: str | ModuleType) -> None:
    """Makes a user's own domain module available to :func:`make_env` and the recipes.

    Args:
        name: The domain's name (``--domain`` value).
        module: The module or its import path; it is imported now and must follow the
            domain contract (:class:`domains.common.contract.Domain`: ``load``, ``SUITE``,
            ``SCENARIOS``, ``DESCRIPTOR_SPACE``, ``raw_descriptor``, ``EPISODE_STEPS``,
            ``NETWORK``).

    Raises:
        domains.common.DomainContractError: If the module lacks a member or has one of the
            wrong kind; the one-line message names them.
    """
    if not isinstance(module, ModuleType):
        module = importlib.import_module(module)
    check_domain(module, name=name)
    DOMAINS[name] = module.__name__


def load_domain(name: str) -> ModuleType:
    """Imports a domain module by name and checks it against the domain contract.

    Raises:
        ValueError: If the name is not a registered domain.
        domains.common.DomainContractError: If the module breaks the contract.
    """
    if name not in DOMAINS:
        raise ValueError(f"unknown domain {name!r}; known domains: {sorted(DOMAINS)}")
    module = importlib.import_module(DOMAINS[name])
    check_domain(module, name=name)
    return module
