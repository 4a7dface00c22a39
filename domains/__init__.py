"""dm_control suite-style MuJoCo domains of MMPRL (paper Sec. IV-A, IV-B).

Each domain is a package with its MJCF (or MJCF builder) and one module with ``Physics``,
``Task``, task constructors registered in ``SUITE``, a ``SCENARIOS`` registry of the
paper's damage and world-change scenarios, ``DESCRIPTOR_SPACE`` and ``raw_descriptor``:

- :mod:`domains.walker2d`: the Gymnasium ``Walker2d-v5`` walker;
- :mod:`domains.hexapod`: an 18-DoF PhantomX-like hexapod.
"""

from domains.common import DescriptorSpace, Scenario, ScenarioRegistry, UnknownScenarioError

__all__ = ["DescriptorSpace", "Scenario", "ScenarioRegistry", "UnknownScenarioError"]
