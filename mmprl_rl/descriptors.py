"""Behaviour descriptor spaces (re-exported from :mod:`domains.common.descriptors`).

The class lives with the domains, the lower layer, so that a domain can declare its own
descriptor bounds without importing the library.
"""

from domains.common.descriptors import DescriptorSpace

__all__ = ["DescriptorSpace"]
