"""The public API: one import per concept, every public object documented."""

import importlib
import inspect

import pytest

PUBLIC_MODULES = ["mmprl_rl", "mmprl_rl.archive", "mmprl_rl.agents", "mmprl_rl.adaptation",
                  "mmprl_rl.qd", "mmprl_rl.emitters", "mmprl_rl.sim.envs",
                  "mmprl_rl.sim.evaluation", "mmprl_rl.networks", "mmprl_rl.viz.plotting",
                  "mmprl_rl.adaptation.experiments", "mmprl_rl.sim.reevaluation",
                  "mmprl_rl.export", "mmprl_rl.map_files", "mmprl_rl.adaptation.session",
                  "mmprl_rl.report", "mmprl_rl.report.data", "mmprl_rl.report.clips",
                  "mmprl_rl.report.browser", "domains", "domains.walker2d", "domains.hexapod",
                  "domains.hexapod.rewards"]


@pytest.mark.parametrize("name", PUBLIC_MODULES)
def test_every_public_object_has_a_docstring(name):
    module = importlib.import_module(name)
    assert module.__doc__, f"{name} has no module docstring"
    assert hasattr(module, "__all__"), f"{name} has no __all__"
    missing = []
    for attr in module.__all__:
        obj = getattr(module, attr)  # AttributeError: __all__ lists a missing name
        if inspect.isclass(obj) or inspect.isfunction(obj):
            if not inspect.getdoc(obj):
                missing.append(attr)
            if inspect.isclass(obj):
                for meth_name, meth in vars(obj).items():
                    if (inspect.isfunction(meth) and not meth_name.startswith("_")
                            and not inspect.getdoc(meth)):
                        missing.append(f"{attr}.{meth_name}")
    assert not missing, f"{name}: public objects without a docstring: {missing}"
