"""Walker2D domain (paper Sec. III-A-2): Gymnasium's Walker2d-v5 walker for dm_control."""

from domains.walker2d.walker2d import (
    ACTUATORS,
    CONTROL_TIMESTEP,
    DESCRIPTOR_LABELS,
    DESCRIPTOR_SPACE,
    EPISODE_STEPS,
    N_SUB_STEPS,
    SCENARIOS,
    SUITE,
    Physics,
    UnknownScenarioError,
    Walk,
    get_model_xml,
    load,
    raw_descriptor,
    walk,
)

__all__ = [
    "ACTUATORS",
    "CONTROL_TIMESTEP",
    "DESCRIPTOR_LABELS",
    "DESCRIPTOR_SPACE",
    "EPISODE_STEPS",
    "N_SUB_STEPS",
    "SCENARIOS",
    "SUITE",
    "Physics",
    "UnknownScenarioError",
    "Walk",
    "get_model_xml",
    "load",
    "raw_descriptor",
    "walk",
]
