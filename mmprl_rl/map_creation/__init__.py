"""MMPRL map creation: Algorithm 1 for several agents sharing one map (Sec. III-C)."""

from mmprl_rl.map_creation.backend import AgentBackend, Candidates
from mmprl_rl.map_creation.config import PRESETS, MapCreationConfig, map_creation_preset
from mmprl_rl.map_creation.driver import MapCreation, RoundReport, starts_from_map
from mmprl_rl.map_creation.local import LocalBackend

__all__ = [
    "AgentBackend",
    "Candidates",
    "LocalBackend",
    "MapCreation",
    "MapCreationConfig",
    "PRESETS",
    "RoundReport",
    "map_creation_preset",
    "starts_from_map",
]
