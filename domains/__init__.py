"""dm_control suite-style MuJoCo domains of MMPRL (paper Sec. IV-A, IV-B).

Each domain is a package whose module follows the domain contract of
:mod:`domains.common.contract` (``docs/domains.md``): ``load``, ``SUITE``, ``SCENARIOS``,
``DESCRIPTOR_SPACE``, ``raw_descriptor``, ``EPISODE_STEPS`` and ``NETWORK``.

- :mod:`domains.walker2d`: the Gymnasium ``Walker2d-v5`` walker;
- :mod:`domains.hexapod`: an 18-DoF PhantomX-like hexapod.

:mod:`domains.common` holds what they share (the contract, the scenario registry, model
edits and descriptor spaces); this package re-exports it.
"""

from domains.common import *  # noqa: F403
from domains.common import __all__  # noqa: F401
