"""MMPRL map creation: Algorithm 1 for several agents sharing one map (Sec. III-C)."""

from mmprl_rl.map_creation.backend import AgentBackend, Candidates
from mmprl_rl.map_creation.config import PRESETS, MapCreationConfig, map_creation_preset
from mmprl_rl.map_creation.driver import MapCreation, RoundReport, starts_from_map
from mmprl_rl.map_creation.local import LocalBackend
from mmprl_rl.map_creation.ray_backend import RayBackend, agent_groups

__all__ = [
    "AgentBackend",
    "Candidates",
    "LocalBackend",
    "MapCreation",
    "MapCreationConfig",
    "PRESETS",
    "RayBackend",
    "RoundReport",
    "agent_groups",
    "map_creation_preset",
    "starts_from_map",
]
