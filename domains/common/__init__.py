"""Pieces shared by the domains: the domain contract and registry, scenario registry,
descriptor spaces."""

from domains.common import contract, descriptors, registry, scenarios
from domains.common.contract import *  # noqa: F403
from domains.common.descriptors import *  # noqa: F403
from domains.common.registry import *  # noqa: F403
from domains.common.scenarios import *  # noqa: F403

__all__ = [*contract.__all__, *descriptors.__all__, *registry.__all__, *scenarios.__all__]
