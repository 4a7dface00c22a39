"""Pieces shared by the domains: the scenario registry and descriptor spaces."""

from domains.common.descriptors import DescriptorSpace
from domains.common.scenarios import Scenario, ScenarioRegistry, UnknownScenarioError

__all__ = ["DescriptorSpace", "Scenario", "ScenarioRegistry", "UnknownScenarioError"]
