"""Hexapod domain (paper Sec. IV-A-1): an 18-DoF PhantomX-like robot, dm_control style."""

from domains.hexapod.hexapod import *  # noqa: F403
from domains.hexapod.hexapod import __all__  # noqa: F401
