"""Walker2D domain (paper Sec. III-A-2): Gymnasium's Walker2d-v5 walker for dm_control."""

from domains.walker2d.walker2d import *  # noqa: F403
from domains.walker2d.walker2d import __all__  # noqa: F401
