"""Export of map elites for a real robot (mmprl_rl.export, recipes/export_policy.py).

The exported files must reproduce the in-library actor (random observations and the
observations of a real rollout of the domain), policy.json must state the archive's and
the domain's facts, export_map's index must list every elite, and an existing export is
never replaced unless asked.
"""

from __future__ import annotations

import hashlib
import importlib.util
import inspect
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from domains.common import load_domain
from mmprl_rl import export as export_module
from mmprl_rl.archive import GridArchive
from mmprl_rl.export import (
    FORMATS,
    ExportError,
    cell_name,
    export_actor,
    export_best,
    export_map,
    observation_layout,
    parse_cell,
)
from mmprl_rl.map_files import map_fingerprint
from mmprl_rl.networks import actor_from_params
from mmprl_rl.sim.envs import make_dm_env
from tests.recipes import load_recipe
from tests.test_adapt_eval import small_map

onnxruntime = pytest.importorskip("onnxruntime", reason="the ONNX export needs pip install "
                                                       "'.[export]' (make install has it)")

DOMAINS = ("walker2d", "hexapod")
PARITY = 1e-6


@pytest.fixture(scope="module", params=DOMAINS)
def exported(request, tmp_path_factory):
    """A saved 3-elite map of each robot, exported whole (export_map from its path)."""
    domain = request.param
    root = tmp_path_factory.mktemp(f"export_{domain}")
    archive = small_map(domain, n=3, seed=1)
    archive.save(root / "map")
    cells = export_map(root / "map", root / "all")
    return {"domain": domain, "root": root, "archive": archive, "cells": cells}


def _actor(archive: GridArchive, cell) -> torch.nn.Module:
    return actor_from_params(archive.network_config, archive.snapshot(cell)["actor"]).module


def _recorded_observations(domain: str, archive: GridArchive, cell, steps: int = 40
                           ) -> np.ndarray:
    """Observations of a short rollout of the elite in its domain's simulation."""
    env = make_dm_env(domain, seed=3)
    actor = _actor(archive, cell)
    observations = []
    ts = env.reset()
    for _ in range(steps):
        obs = np.asarray(ts.observation["observation"], dtype=np.float32)
        observations.append(obs)
        with torch.no_grad():
            action = actor(torch.from_numpy(obs)[None])[0].numpy()
        ts = env.step(action.astype(np.float64))
        if ts.last():
            ts = env.reset()
    return np.stack(observations)


def _run_files(directory: Path, obs: np.ndarray) -> dict[str, np.ndarray]:
    program = torch.export.load(directory / FORMATS["torch_export"]).module()
    with torch.no_grad():
        from_pt2 = program(torch.from_numpy(obs)).numpy()
    session = onnxruntime.InferenceSession(str(directory / FORMATS["onnx"]),
                                           providers=["CPUExecutionProvider"])
    return {"torch_export": from_pt2,
            "onnx": session.run(["action"], {"observation": obs})[0]}


def test_exported_files_reproduce_the_actor(exported):
    archive = exported["archive"]
    rng = np.random.default_rng(0)
    config = archive.network_config
    for cell, directory in exported["cells"].items():
        actor = _actor(archive, cell)
        random_obs = (3 * rng.standard_normal((256, config.obs_dim))).astype(np.float32)
        recorded = _recorded_observations(exported["domain"], archive, cell)
        for obs in (random_obs, recorded, recorded[:1]):  # a batch of one too
            with torch.no_grad():
                expected = actor(torch.from_numpy(obs)).numpy()
            assert expected.shape == (len(obs), config.action_dim)
            for fmt, got in _run_files(directory, obs).items():
                assert got.shape == expected.shape, fmt
                assert np.max(np.abs(got - expected)) <= PARITY, (fmt, cell)
            # actions well away from 0: a relative scaling error of 1e-4 would show
            assert np.max(np.abs(expected)) > 1e-2


def test_observation_layout_names_the_recorded_entries(exported):
    domain, archive = exported["domain"], exported["archive"]
    layout = {s["name"]: slice(s["start"], s["stop"])
              for s in observation_layout(domain)}
    starts = [s["start"] for s in observation_layout(domain)]
    stops = [s["stop"] for s in observation_layout(domain)]
    assert starts[0] == 0 and starts[1:] == stops[:-1]
    assert stops[-1] == load_domain(domain).OBSERVATION_SIZE == archive.network_config.obs_dim
    obs = _recorded_observations(domain, archive, next(iter(exported["cells"])), steps=10)
    if domain == "walker2d":
        assert np.all(np.abs(obs[:, layout["torso_z"]] - 1.25) < 0.1)  # stands at reset
        assert np.all(np.abs(obs[:, layout["joint_velocities"]]) <= 10.0)
    else:
        quaternion = obs[:, layout["body_quaternion"]]
        np.testing.assert_allclose(np.linalg.norm(quaternion, axis=1), 1.0, atol=1e-5)
        assert set(np.unique(obs[:, layout["leg_contacts"]])) <= {0.0, 1.0}
        assert np.all(np.abs(obs[:, layout["body_height"]] - 0.2) < 0.05)
        assert obs[:, layout["joint_angles"]].shape[1] == 18


def test_policy_json_states_the_archives_and_domains_facts(exported):
    domain, archive, root = exported["domain"], exported["archive"], exported["root"]
    module = load_domain(domain)
    config = archive.network_config
    space = archive.descriptor_space
    for cell, directory in exported["cells"].items():
        policy = json.loads((directory / "policy.json").read_text())
        elite = archive.elite(cell, with_snapshot=False)
        assert policy["domain"] == domain and tuple(policy["cell"]) == cell
        assert policy["cell_index"] == elite.index
        assert policy["distance"] == elite.performance
        assert policy["descriptor"]["raw"] == elite.raw_descriptor.tolist()
        assert policy["descriptor"]["cell_value"] == space.value(np.asarray(cell)).tolist()
        assert policy["descriptor"]["labels"] == list(space.labels)
        assert policy["provenance"] == {"agent_id": elite.agent_id,
                                        "iteration": elite.iteration,
                                        "map_update": elite.map_update,
                                        "wall_time": elite.wall_time}
        assert policy["action"]["low"] == config.action_low == module.NETWORK["action_low"]
        assert policy["action"]["high"] == config.action_high
        assert policy["action"]["size"] == config.action_dim == len(policy["action"]["names"])
        assert policy["observation"]["size"] == config.obs_dim
        assert policy["observation"]["layout"] == observation_layout(domain)
        assert policy["observation"]["normalisation"] == "none"
        clipped = {s["name"]: s["clip"] for s in policy["observation"]["layout"]}
        if domain == "walker2d":  # the domain's own clip, read back from its module
            velocity = [-module.VELOCITY_CLIP, module.VELOCITY_CLIP]
            assert clipped == {"torso_z": None, "torso_angle": None, "joint_angles": None,
                               "root_velocities": velocity, "joint_velocities": velocity}
        else:
            assert set(clipped.values()) == {None}
        assert policy["control_period_s"] == module.CONTROL_TIMESTEP
        assert policy["episode_steps"] == module.EPISODE_STEPS
        assert policy["network"]["actor_hidden"] == list(config.actor_hidden)
        assert policy["map"] == {"path": str((root / "map").resolve()),
                                 "fingerprint": map_fingerprint(root / "map")}
        assert sorted(policy["files"]) == sorted(FORMATS)
        for fmt, entry in policy["files"].items():
            assert entry["file"] == FORMATS[fmt]
            assert (directory / entry["file"]).is_file()
            assert entry["sha256"] == "sha256:" + hashlib.sha256(
                (directory / entry["file"]).read_bytes()).hexdigest()
        assert policy["files"]["onnx"]["opset"] >= 17
        assert all(d <= 1e-5 for d in policy["export_check"]["max_abs_diff"].values())
    expected_period = {"walker2d": 0.008, "hexapod": 0.05}[domain]
    assert policy["control_period_s"] == pytest.approx(expected_period)


def test_index_lists_every_elite_and_each_directory_loads(exported):
    archive, root = exported["archive"], exported["root"]
    index = json.loads((root / "all" / "index.json").read_text())
    names = {cell_name(c) for c in archive.as_columns()["cell"].tolist()}
    assert set(index["cells"]) == names == {cell_name(c) for c in exported["cells"]}
    assert sorted(p.name for p in (root / "all" / "cells").iterdir()) == sorted(names)
    assert tuple(index["best"]) == archive.best(with_snapshot=False).cell
    assert index["map"]["fingerprint"] == map_fingerprint(root / "map")
    obs = np.zeros((1, archive.network_config.obs_dim), dtype=np.float32)
    for name, entry in index["cells"].items():
        cell = tuple(entry["cell"])
        assert cell_name(cell) == name
        assert entry["distance"] == archive.elite(cell, with_snapshot=False).performance
        directory = root / "all" / entry["dir"]
        assert json.loads((directory / "policy.json").read_text())["cell"] == list(cell)
        with torch.no_grad():
            expected = _actor(archive, cell)(torch.from_numpy(obs)).numpy()
        for got in _run_files(directory, obs).values():
            assert np.max(np.abs(got - expected)) <= PARITY


def test_export_best_and_an_archive_object_with_its_map_path(tmp_path):
    archive = small_map("walker2d", n=3, seed=2)
    archive.save(tmp_path / "map")
    files = export_best(archive, tmp_path / "best", formats=["torch_export"],
                        map_path=tmp_path / "map")
    assert set(files) == {"torch_export", "policy"}
    assert sorted(p.name for p in (tmp_path / "best").iterdir()) == ["actor.pt2",
                                                                      "policy.json"]
    policy = json.loads(files["policy"].read_text())
    assert tuple(policy["cell"]) == archive.best(with_snapshot=False).cell
    assert policy["map"]["fingerprint"] == map_fingerprint(tmp_path / "map")
    # without a map path nothing is claimed about the map
    files = export_actor(archive, archive.best().cell, tmp_path / "no_path", formats="onnx")
    assert json.loads(files["policy"].read_text())["map"] == {"path": None,
                                                              "fingerprint": None}
    # an archive that changed since its save is refused against that save
    archive.add(archive.sample(1, generator=torch.Generator().manual_seed(0)).snapshots,
                [99.0], [archive.descriptor_space.low])
    with pytest.raises(ExportError, match="differs from the map saved at"):
        export_best(archive, tmp_path / "stale", map_path=tmp_path / "map")
    assert not (tmp_path / "stale").exists()
    before = map_fingerprint(tmp_path / "map")
    archive.save(tmp_path / "map")
    assert map_fingerprint(tmp_path / "map") != before


def test_an_existing_export_is_never_replaced_silently(tmp_path):
    archive = small_map("walker2d", n=3, seed=3)
    first, second = archive.as_columns()["cell"][:2].tolist()
    out = tmp_path / "out"
    export_actor(archive, first, out, formats=["torch_export"])
    policy = (out / "policy.json").read_bytes()
    with pytest.raises(ExportError, match=r"already exists and is not empty.*overwrite=True"):
        export_actor(archive, second, out, formats=["torch_export"])
    with pytest.raises(ExportError, match="already exists"):
        export_map(archive, out, formats=["torch_export"])
    assert (out / "policy.json").read_bytes() == policy
    export_actor(archive, second, out, formats=["torch_export"], overwrite=True)
    assert json.loads((out / "policy.json").read_text())["cell"] == second
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no debris left
    (tmp_path / "empty").mkdir()  # an empty directory holds nothing to lose
    export_actor(archive, first, tmp_path / "empty", formats=["torch_export"])


def test_bad_cells_and_formats_are_refused_in_one_line(tmp_path):
    archive = small_map("walker2d", n=3, seed=4)
    filled = {tuple(c) for c in archive.as_columns()["cell"].tolist()}
    empty = next(c for c in np.ndindex(archive.grid_shape) if c not in filled)
    out = tmp_path / "out"
    cases = {(1, 2, 3, 0, 4, 9): r"cell \(1, 2, 3, 0, 4, 9\) is outside the grid "
                                 r"\(5, 5, 5, 5, 5, 5\)",
             (1, 2, 3): r"cell \(1, 2, 3\) has 3 coordinates, the grid .* needs 6",
             empty: rf"cell \({', '.join(map(str, empty))}\) is empty: the map has no "
                    rf"elite there \(3 elites; the best is in cell"}
    for cell, message in cases.items():
        with pytest.raises(ExportError, match=message) as info:
            export_actor(archive, cell, out)
        assert "\n" not in str(info.value)
    with pytest.raises(ExportError, match="unknown export format"):
        export_actor(archive, next(iter(filled)), out, formats=["torchscript"])
    with pytest.raises(ExportError, match="not a list of integers"):
        parse_cell("1,2,x")
    assert parse_cell("1, 2,3_0,4,1") == (1, 2, 3, 0, 4, 1)
    empty_map = GridArchive(archive.descriptor_space, network_config=archive.network_config,
                            domain="walker2d")
    with pytest.raises(ExportError, match="the map is empty"):
        export_best(empty_map, out)
    assert not out.exists()


def test_onnx_without_its_packages_is_one_clear_line(tmp_path, monkeypatch):
    archive = small_map("walker2d", n=1)
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "onnxruntime" else real(name, *a))
    cell = archive.best().cell
    with pytest.raises(ExportError, match=r"the onnx format needs onnx, onnxscript, "
                                          r"onnxruntime \(missing: onnxruntime\): pip "
                                          r"install 'mmprl-rl\[export\]'"):
        export_actor(archive, cell, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    export_actor(archive, cell, tmp_path / "out", formats=["torch_export"])  # still works


# -- the recipe -----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def saved_walker(tmp_path_factory):
    root = tmp_path_factory.mktemp("recipe")
    small_map("walker2d", n=3, seed=5).save(root / "run" / "map")
    return root


def _refused(capsys, argv: list[str]) -> str:
    with pytest.raises(SystemExit) as info:
        load_recipe("export_policy").main(argv)
    assert info.value.code == 2
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err and captured.out == ""
    lines = [line for line in captured.err.splitlines() if line.strip()]
    assert all(line.startswith(("usage:", " ")) for line in lines[:-1]), captured.err
    return lines[-1].partition(": error: ")[2]


def test_recipe_refuses_bad_input_in_one_line(saved_walker, capsys):
    run, out = saved_walker / "run", str(saved_walker / "out")
    archive = GridArchive.load(run / "map")
    filled = {tuple(c) for c in archive.as_columns()["cell"].tolist()}
    empty = next(c for c in np.ndindex(archive.grid_shape) if c not in filled)
    message = _refused(capsys, ["--map", str(run), "--cell", "1,2,3,0,4,9", "--out", out])
    assert message == "--cell: cell (1, 2, 3, 0, 4, 9) is outside the grid (5, 5, 5, 5, 5, " \
                      "5) (coordinates from 0 to bins - 1)"
    message = _refused(capsys, ["--map", str(run), "--cell", ",".join(map(str, empty)),
                                "--out", out])
    assert message.startswith(f"--cell: cell {empty} is empty")
    assert "--map" in _refused(capsys, ["--map", str(saved_walker / "nothing"), "--best",
                                        "--out", out])
    assert "not a list of integers" in _refused(capsys, ["--map", str(run), "--cell", "a,b",
                                                         "--out", out])
    (saved_walker / "foreign").mkdir()
    assert "not an mmprl_rl archive" in _refused(
        capsys, ["--map", str(saved_walker / "foreign"), "--best", "--out", out])
    assert "one of the arguments" in _refused(capsys, ["--map", str(run), "--out", out])
    assert not Path(out).exists()


def test_recipe_exports_best_and_all(saved_walker, capsys):
    run = saved_walker / "run"
    out = saved_walker / "best"
    assert load_recipe("export_policy").main(["--map", str(run), "--best", "--out",
                                              str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    archive = GridArchive.load(run / "map")
    assert tuple(printed["cell"]) == archive.best(with_snapshot=False).cell
    assert sorted(p.name for p in out.iterdir()) == ["actor.onnx", "actor.pt2", "policy.json"]
    message = _refused(capsys, ["--map", str(run), "--best", "--out", str(out)])
    assert message.startswith("--best: ") and "already exists" in message
    assert load_recipe("export_policy").main(["--map", str(run), "--all", "--out",
                                              str(saved_walker / "all"), "--formats",
                                              "onnx"]) == 0
    assert json.loads(capsys.readouterr().out)["cells"] == len(archive)
    index = json.loads((saved_walker / "all" / "index.json").read_text())
    assert index["files"] == {"onnx": "actor.onnx"} and len(index["cells"]) == len(archive)
    assert load_recipe("export_policy").FORMAT_CHOICES == tuple(FORMATS)
    shutil.rmtree(saved_walker / "all")


def test_every_public_name_is_documented():
    assert export_module.__doc__
    for name in export_module.__all__:
        obj = getattr(export_module, name)
        if callable(obj):
            assert inspect.getdoc(obj), name
