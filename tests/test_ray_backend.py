"""The MMPRL emitter's agents on Ray: same map as the local backend, dead workers, resume.

Ray runs in-process on 2 CPUs, as on a machine with no cluster.
"""

import os
import signal
import threading

import numpy as np
import pytest
import torch

from mmprl_rl.cli import main
from mmprl_rl.emitters import LocalBackend
from mmprl_rl.emitters.ray_agents import RayBackend, agent_groups
from mmprl_rl.presets import preset
from mmprl_rl.qd import QDLoop

ray = pytest.importorskip("ray", reason="the Ray backend's tests need pip install .[ray]")


def cli_main(domain, argv):
    return main("mmprl", argv, domain=domain)


def smoke(domain="walker2d", total_map_updates=15):
    """Three agents (so a 2-worker split has a one-agent group), elites re-selected."""
    config = preset("mmprl", domain, "smoke")
    return config.replace(
        emitter=config.emitter.replace(num_agents=3, i_init=(2, 2, 3), freq=2),
        loop=config.loop.replace(total_map_updates=total_map_updates, checkpoint_every=2))


def on(backend):
    """The run's MMPRL emitter with its agents on ``backend``."""
    return lambda config: config.emitter.build(config, backend=backend)


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             object_store_memory=256 * 2**20)
    yield
    ray.shutdown()


def assert_same_map(a, b):
    assert len(a) == len(b) > 0
    for ea, eb in zip(sorted(a, key=lambda e: e.cell), sorted(b, key=lambda e: e.cell),
                      strict=True):
        assert ea.cell == eb.cell and ea.performance == eb.performance
        np.testing.assert_array_equal(ea.raw_descriptor, eb.raw_descriptor)
        assert (ea.snapshot == eb.snapshot).all()


def cells(archive):
    return {e.cell: e.performance for e in archive}


# -- pieces that need no Ray ---------------------------------------------------------------
def test_agent_groups_split_contiguously_and_reject_bad_counts():
    assert agent_groups(8, 2) == [[0, 1, 2, 3], [4, 5, 6, 7]]
    assert agent_groups(3, 2) == [[0, 1], [2]]
    assert agent_groups(5, 5) == [[0], [1], [2], [3], [4]]
    for bad in (0, 4):
        with pytest.raises(ValueError, match="between 1 and the number of agents"):
            agent_groups(3, bad)


def test_a_group_of_agents_evolves_as_in_the_whole_run():
    """LocalBackend(agents=[1, 2]) gives agents 1 and 2 exactly what the 3-agent run does."""
    config = smoke()
    whole, group = LocalBackend(config), LocalBackend(config, agents=[1, 2])
    try:
        previous = None
        for it in range(4):
            starts = {}
            if it == 3:  # agent 2 loads agent 0's network, as after a switch to the map
                starts = {2: previous.snapshots[0]}
            a, b = whole.run_iteration(starts), group.run_iteration(starts)
            np.testing.assert_array_equal(a.performance[1:], b.performance)
            np.testing.assert_array_equal(a.raw_descriptor[1:], b.raw_descriptor)
            assert (a.snapshots[1:] == b.snapshots).all()
            previous = a
        assert b.train_stats, "the agents trained"
        with pytest.raises(ValueError, match="runs agents"):
            group.run_iteration({0: previous.snapshots[0]})
        with pytest.raises(ValueError, match=r"checkpoint holds agents \[1, 2\]"):
            whole.load_state_dict(group.state_dict())
    finally:
        whole.close()
        group.close()
    for bad in ([], [0, 2], [2, 3], [-1, 0]):
        with pytest.raises(ValueError, match="contiguous"):
            LocalBackend(config, agents=bad)


# -- Ray ---------------------------------------------------------------------------------
@pytest.mark.parametrize("domain", ["walker2d", "hexapod"])
def test_ray_backend_gives_the_same_map_as_the_local_backend(tmp_path, local_ray, domain):
    config = smoke(domain, total_map_updates=12 if domain == "hexapod" else 15)
    local = QDLoop(config, out_dir=tmp_path / "local", tensorboard=False)
    local.run(progress=False)
    with RayBackend(config, num_workers=2) as backend:
        assert backend.groups == [[0, 1], [2]]
        assert len(set(backend.worker_pids())) == 2
        on_ray = QDLoop(config, out_dir=tmp_path / "ray", emitter=on(backend),
                        tensorboard=False)
        on_ray.run(progress=False)
    assert on_ray.map_updates == local.map_updates and on_ray.env_steps == local.env_steps
    assert_same_map(local.archive, on_ray.archive)


def test_a_killed_worker_is_restarted_and_the_map_loses_nothing(tmp_path, local_ray):
    config = smoke(total_map_updates=24)
    before: dict = {}

    with RayBackend(config, num_workers=2) as backend:
        run = QDLoop(config, out_dir=tmp_path / "run", emitter=on(backend),
                     tensorboard=False)
        victim = backend.worker_pids()[1]

        def kill_during_next_round(report):
            if report.round == 3:  # after the round-2 checkpoint, one round after it
                before.update(cells(run.archive))
                threading.Timer(0.05, os.kill, (victim, signal.SIGKILL)).start()

        with pytest.warns(RuntimeWarning, match="worker 1 .* died"):
            run.run(progress=False, callback=kill_during_next_round)
        assert backend.restarts == 1
        assert victim not in backend.worker_pids()
    assert run.map_updates == config.loop.total_map_updates
    after = cells(run.archive)
    assert before and set(before) <= set(after)
    assert all(after[cell] >= perf for cell, perf in before.items())


def test_ray_run_resumes_like_an_uninterrupted_one(tmp_path, local_ray):
    config = smoke()
    whole = QDLoop(config, out_dir=tmp_path / "whole", tensorboard=False)
    whole.run(progress=False)
    with RayBackend(config, num_workers=2) as backend:
        part = QDLoop(config, out_dir=tmp_path / "part", emitter=on(backend),
                      tensorboard=False)
        for _ in range(3):
            part.step()
        part.checkpoint()
        part.step()  # lost with the "crash"
    with pytest.raises(ValueError, match="'ray' backend"):
        QDLoop.resume(tmp_path / "part", tensorboard=False)
    with RayBackend(config, num_workers=3) as other_split, \
            pytest.raises(ValueError, match="num_workers=2"):
        QDLoop.resume(tmp_path / "part", emitter=on(other_split), tensorboard=False)
    with RayBackend(config, num_workers=2) as backend:
        resumed = QDLoop.resume(tmp_path / "part", emitter=on(backend), tensorboard=False)
        assert resumed.round == 3
        resumed.run(progress=False)
    assert_same_map(whole.archive, resumed.archive)
    assert resumed.env_steps == whole.env_steps


def test_recipe_flag_runs_and_resumes_on_ray(tmp_path, local_ray, capsys):
    out = tmp_path / "cli"
    args = ["--preset", "smoke", "--out", str(out), "--no-progress", "--backend", "ray",
            "--workers", "2", "--map-updates", "6"]
    assert cli_main("walker2d", args) == 0
    assert '"map_updates": 6' in capsys.readouterr().out
    assert cli_main("walker2d", [*args[:-1], "10", "--resume"]) == 0
    assert '"map_updates": 10' in capsys.readouterr().out
    with pytest.raises(SystemExit, match="--address needs --backend ray"):
        cli_main("walker2d", ["--preset", "smoke", "--out", str(tmp_path / "x"),
                              "--address", "auto"])
    torch.set_num_threads(1)
