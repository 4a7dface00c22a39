"""Loading a recipe, benchmark or tool script as a module, so that tests run its
``main(argv)`` or its functions in-process."""

import importlib.util
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"
BENCHMARKS = ROOT / "benchmarks"
TOOLS = ROOT / "tools"


def _load(path: Path, name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_recipe(name: str) -> ModuleType:
    """``recipes/<name>.py`` as a module (its ``main(argv)`` runs in this process)."""
    return _load(RECIPES / f"{name}.py", f"recipe_{name}")


def load_benchmark(name: str) -> ModuleType:
    """``benchmarks/<name>.py`` as a module (its ``main(argv)`` runs in this process)."""
    return _load(BENCHMARKS / f"{name}.py", f"benchmark_{name}")


def load_tool(name: str) -> ModuleType:
    """``tools/<name>.py`` as a module (its ``main(argv)`` runs in this process)."""
    return _load(TOOLS / f"{name}.py", f"tool_{name}")
