"""Importing users' own modules (new scenarios, domains) before a recipe parses names."""

from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import Path
from types import ModuleType

__all__ = ["import_plugin"]


def import_plugin(spec: str) -> ModuleType:
    """Imports a user's module by file path (``*.py``) or by dotted module name.

    Importing it runs its registrations, e.g. ``SCENARIOS.register(...)`` of a new scenario
    form or :func:`domains.common.registry.register_domain`.

    Raises:
        ValueError: If the file does not exist or the module cannot be imported; the
            message names the value.
    """
    if spec.endswith(".py"):
        path = Path(spec).resolve()
        if not path.is_file():
            raise ValueError(f"plugin file {spec!r} does not exist")
        name = f"mmprl_plugin_{path.stem}"
        module_spec = importlib.util.spec_from_file_location(name, path)
        if module_spec is None or module_spec.loader is None:
            raise ValueError(f"cannot import plugin file {spec!r}")
        module = importlib.util.module_from_spec(module_spec)
        sys.modules[name] = module
        module_spec.loader.exec_module(module)
        return module
    try:
        return importlib.import_module(spec)
    except ImportError as err:
        raise ValueError(f"cannot import plugin module {spec!r}: {err}") from err
