"""The MMPRL emitter's agents on Ray: same map as the local backend, dead workers, resume.

Ray runs in-process on 2 CPUs, as on a machine with no cluster; the slow tests at the end
start a cluster of several Ray nodes on this machine (``ray.cluster_utils.Cluster``) and a
driver that is killed.
"""

import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch

from mmprl_rl.cli import main
from mmprl_rl.emitters import LocalBackend
from mmprl_rl.emitters.ray_backend import WORKER_NICENESS_ENV, RayBackend, agent_groups
from mmprl_rl.qd import QDLoop
from tests.recipes import ROOT
from tests.small_runs import AGENTS_ONLY, agents_only

ray = pytest.importorskip("ray", reason="the Ray backend's tests need pip install .[ray]")


def cli_main(domain, argv):
    return main("mmprl", argv, domain=domain)


def smoke(domain="walker2d", total_map_updates=15):
    """Three agents (so a 2-worker split has a one-agent group), elites re-selected; the
    smoke preset's agents without its children."""
    config = agents_only(domain)
    return config.replace(
        emitter=config.emitter.replace(num_agents=3, i_init=(2, 2, 3), freq=2),
        loop=config.loop.replace(total_map_updates=total_map_updates, checkpoint_every=2))


def on(backend):
    """The run's MMPRL emitter with its agents on ``backend``."""
    return lambda config: config.emitter.build(config, backend=backend)


@pytest.fixture(scope="module")
def workers_at_our_priority():
    """Ray's workers at this process's priority, as a Ray the backend starts has them
    (Ray's default, nice 15, starved them beside a demo run until their start timed out
    and Ray started them again, without end)."""
    saved = os.environ.get(WORKER_NICENESS_ENV)
    os.environ[WORKER_NICENESS_ENV] = "0"
    yield
    if saved is None:
        os.environ.pop(WORKER_NICENESS_ENV, None)
    else:
        os.environ[WORKER_NICENESS_ENV] = saved


@pytest.fixture(scope="module")
def local_ray(workers_at_our_priority):
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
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
        # agent i's state does not depend on its group: the whole run's state regroups
        state = whole.state_dict(include_replay=True)
        assert [a["agent"] for a in state["agent_states"]] == [0, 1, 2]
        regrouped = LocalBackend(config, agents=[1, 2])
        older = LocalBackend(config, agents=[1, 2])
        try:
            regrouped.load_state_dict(state)
            # the older layout (one ensemble state for the group) still loads
            older.load_state_dict({
                "backend": "local", "agents": [0, 1, 2],
                "ensemble": whole.ensemble.state_dict(include_replay=True),
                "train_rng": [e.task.random.get_state() for e in whole.train_env.envs],
                "eval_rng": [e.task.random.get_state() for e in whole.eval_env.envs]})
            a, b, c = (x.run_iteration({}) for x in (whole, regrouped, older))
            for other in (b, c):
                np.testing.assert_array_equal(a.performance[1:], other.performance)
                assert (a.snapshots[1:] == other.snapshots).all()
            assert b.train_stats and b.train_stats == c.train_stats
        finally:
            regrouped.close()
            older.close()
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
    if domain == "walker2d":  # with iso+line children beside the agents on Ray
        from mmprl_rl.emitters import IsoLineConfig

        config = config.replace(side_emitters={"iso_line": IsoLineConfig(offspring=2)})
    local = QDLoop(config, out_dir=tmp_path / "local", tensorboard=False)
    local.run(progress=False)
    with RayBackend(config, num_workers=2) as backend:
        assert backend.groups == [[0, 1], [2]]
        assert len(set(backend.worker_pids())) == 2
        on_ray = QDLoop(config, out_dir=tmp_path / "ray", emitter=on(backend),
                        tensorboard=False)
        if config.side_emitters:  # the children run on Ray actors too
            from mmprl_rl.emitters.ray_offspring import RayOffspringEvaluator

            assert isinstance(on_ray.emitter.evaluator, RayOffspringEvaluator)
        on_ray.run(progress=False)
    assert on_ray.map_updates == local.map_updates and on_ray.env_steps == local.env_steps
    assert_same_map(local.archive, on_ray.archive)


def test_more_workers_than_cpus_are_refused_in_one_line(local_ray):
    with pytest.raises(ValueError, match=r"num_workers=3 needs 3 CPUs \(1 each\), the Ray "
                                         r"cluster has 2: ask for at most 2 workers"):
        RayBackend(smoke(), num_workers=3)


def test_a_ray_the_backend_starts_is_its_own_whatever_cluster_the_machine_names():
    # RAY_ADDRESS (like Ray's record of the last cluster started here) names another
    # cluster; the backend, given no address, must not try to join it
    code = ("import sys; from mmprl_rl.emitters.ray_backend import RayBackend\n"
            "from tests.test_ray_backend import smoke\n"
            "with RayBackend(smoke(), num_workers=1, ray_init_kwargs={'num_cpus': 1}) as b:\n"
            "    print('own', len(b.worker_pids()))\n")
    env = {**os.environ, "RAY_ADDRESS": "127.0.0.1:9"}
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.stdout.strip().endswith("own 1"), proc.stderr[-2000:]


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


def test_a_killed_offspring_worker_is_replaced_and_the_map_is_the_one_without_the_loss(
        tmp_path, local_ray):
    from mmprl_rl.emitters import IsoLineConfig

    config = smoke(total_map_updates=45).replace(
        side_emitters={"iso_line": IsoLineConfig(offspring=4, iso_sigma=1.0)})
    alone = QDLoop(config, out_dir=tmp_path / "alone", tensorboard=False)
    alone.run(progress=False)
    alone.emitter.close()
    with RayBackend(config, num_workers=2) as backend:
        run = QDLoop(config, out_dir=tmp_path / "run", emitter=on(backend),
                     tensorboard=False)
        evaluator = run.emitter.evaluator
        victim = evaluator.worker_pids()[0]

        def kill_during_next_round(report):
            if report.round == 3:
                threading.Timer(0.05, os.kill, (victim, signal.SIGKILL)).start()

        with pytest.warns(RuntimeWarning, match="offspring worker 0 died"):
            run.run(progress=False, callback=kill_during_next_round)
        assert evaluator.restarts == 1 and backend.restarts == 0
        assert victim not in evaluator.worker_pids()
    assert run.map_updates == alone.map_updates
    assert_same_map(run.archive, alone.archive)
    # every episode offered, not only the elites kept, is the one of the run without it
    offered = [(tmp_path / d / "candidates.csv").read_text() for d in ("run", "alone")]
    assert offered[0] == offered[1]


def checkpoint_after_three_rounds(config, out_dir, emitter=None):
    """Three rounds, a checkpoint, and one more round lost with a "crash"."""
    part = QDLoop(config, out_dir=out_dir, emitter=emitter, tensorboard=False)
    for _ in range(3):
        part.step()
    part.checkpoint()
    part.step()
    return part


def test_a_checkpoint_resumes_on_any_backend_and_number_of_workers(tmp_path, local_ray):
    """Agent i's state does not depend on its group, nor a child simulation's on its
    worker: Ray (2 workers) -> local, Ray (2) -> Ray (3), local -> Ray (2), each like the
    uninterrupted run, with iso+line children beside the agents."""
    from mmprl_rl.emitters import IsoLineConfig

    config = smoke().replace(side_emitters={"iso_line": IsoLineConfig(offspring=3)})
    whole = QDLoop(config, out_dir=tmp_path / "whole", tensorboard=False)
    whole.run(progress=False)

    def finish(out_dir, backend=None):
        resumed = QDLoop.resume(out_dir, emitter=None if backend is None else on(backend),
                                tensorboard=False)
        assert resumed.round == 3
        resumed.run(progress=False)
        assert_same_map(whole.archive, resumed.archive)
        assert resumed.env_steps == whole.env_steps

    with RayBackend(config, num_workers=2) as backend:
        checkpoint_after_three_rounds(config, tmp_path / "ray", on(backend))
    shutil.copytree(tmp_path / "ray", tmp_path / "ray-again")
    finish(tmp_path / "ray")
    # three workers on the fixture's two CPUs
    with RayBackend(config, num_workers=3, cpus_per_worker=0.5) as backend:
        finish(tmp_path / "ray-again", backend)
    checkpoint_after_three_rounds(config, tmp_path / "local").emitter.close()
    with RayBackend(config, num_workers=2) as backend:
        finish(tmp_path / "local", backend)
    with RayBackend(config.replace(emitter=config.emitter.replace(num_agents=2, i_init=(2, 2))),
                    num_workers=1) as fewer, \
            pytest.raises(ValueError, match=r"holds agents \[0, 1, 2\], the run has agents 0..1"):
        QDLoop.resume(tmp_path / "ray-again", emitter=on(fewer), tensorboard=False)


def test_recipe_flag_runs_and_resumes_on_ray(tmp_path, local_ray, capsys):
    out = tmp_path / "cli"
    args = ["--preset", "smoke", *AGENTS_ONLY, "--out", str(out), "--no-progress",
            "--backend", "ray", "--workers", "2", "--map-updates", "6"]
    assert cli_main("walker2d", args) == 0
    assert '"map_updates": 6' in capsys.readouterr().out
    assert cli_main("walker2d", [*args[:-1], "10", "--resume"]) == 0
    assert '"map_updates": 10' in capsys.readouterr().out
    with pytest.raises(SystemExit, match="2"):  # argparse: --address needs --backend ray
        cli_main("walker2d", ["--preset", "smoke", "--out", str(tmp_path / "x"),
                              "--address", "auto"])
    torch.set_num_threads(1)


# -- slow: a killed driver, several nodes --------------------------------------------------
DRIVER = """
import sys, time
from mmprl_rl.emitters.ray_backend import RayBackend
from tests.small_runs import agents_only
config = agents_only("walker2d")
config = config.replace(emitter=config.emitter.replace(num_agents=1, i_init=(2,)))
backend = RayBackend(config, num_workers=1, ray_init_kwargs={
    "num_cpus": 1, "log_to_driver": False, "object_store_memory": 128 * 2**20})
backend.worker_pids()
print("ready", flush=True)
time.sleep(600)
"""


NICENESS_DRIVER = """
import os
from mmprl_rl.emitters.ray_backend import RayBackend
from tests.small_runs import agents_only
config = agents_only("walker2d")
config = config.replace(emitter=config.emitter.replace(num_agents=1, i_init=(2,)))
with RayBackend(config, num_workers=1, ray_init_kwargs={
        "num_cpus": 1, "log_to_driver": False, "object_store_memory": 128 * 2**20}) as b:
    print(os.getpriority(os.PRIO_PROCESS, 0),
          os.getpriority(os.PRIO_PROCESS, b.worker_pids()[0]), flush=True)
"""


@pytest.mark.slow
def test_workers_of_a_ray_the_backend_starts_run_at_the_drivers_priority():
    """Ray's default starts workers at nice 15, where any other busy program takes their
    cores; the backend's own Ray gives them the driver's niceness (3 above this one's)."""
    env = {k: v for k, v in os.environ.items() if k != "RAY_worker_niceness"}
    expected = min(os.nice(0) + 3, 19)
    out = subprocess.run([sys.executable, "-c", NICENESS_DRIVER], env=env,
                         capture_output=True, text=True, timeout=120,
                         preexec_fn=lambda: os.nice(3))
    assert out.returncode == 0, out.stderr[-2000:]
    driver, worker = map(int, out.stdout.split())
    assert driver == expected and worker == driver


def descendants(root):
    """Pids of the processes under ``root`` (Linux /proc), with their start times."""
    table = {}
    for name in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{name}/stat") as f:
                rest = f.read().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        table[int(name)] = (int(rest[1]), rest[19])
    found, frontier = {}, [root]
    while frontier:
        parent = frontier.pop()
        for pid, (ppid, start) in table.items():
            if ppid == parent:
                found[pid] = start
                frontier.append(pid)
    return found


def still_running(procs):
    running = []
    for pid, start in procs.items():
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[19] == start:
                    running.append(pid)
        except OSError:
            pass
    return running


@pytest.mark.slow
@pytest.mark.skipif(not os.path.exists("/proc/self/stat"), reason="reads Linux /proc")
def test_a_killed_driver_leaves_no_ray_processes_behind():
    """SIGKILL gives Ray no chance to shut down; the backend's watchdog stops what is left
    (Ray's own agents otherwise stay about a minute, docs/map_creation.md)."""
    driver = subprocess.Popen([sys.executable, "-c", DRIVER], stdout=subprocess.PIPE,
                              stderr=subprocess.DEVNULL, text=True)
    procs = {}
    try:
        assert driver.stdout.readline().strip() == "ready"
        procs = descendants(driver.pid)
        assert len(procs) >= 4, "Ray's processes and the watchdog run under the driver"
    finally:
        driver.kill()
        driver.wait()
    deadline = time.monotonic() + 20
    while still_running(procs) and time.monotonic() < deadline:
        time.sleep(0.5)
    left = still_running(procs)
    for pid in left:  # do not leave them to the next tests
        os.kill(pid, signal.SIGKILL)
    assert not left, f"processes left 20 s after the driver was killed: {left}"


@pytest.mark.slow
def test_two_recipes_on_ray_at_once_give_the_maps_they_give_alone(tmp_path):
    """Each recipe starts a Ray of its own: neither joins, stops or slows the other into a
    different map (two users' runs, or a run beside the tests, on one machine)."""
    from mmprl_rl.archive import GridArchive

    def args(seed, backend):
        return ["--preset", "smoke", *AGENTS_ONLY, "--seed", str(seed), "--no-progress",
                "--map-updates", "12", "--backend",
                backend, "--out", str(tmp_path / f"{backend}_{seed}")]

    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    runs = [subprocess.Popen([sys.executable, str(ROOT / "recipes" / "mmprl_walker2d.py"),
                              *args(seed, "ray"), "--workers", "2"], cwd=tmp_path, env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            for seed in (0, 1)]
    errors = [run.communicate(timeout=600)[1] for run in runs]
    assert [run.returncode for run in runs] == [0, 0], [e[-2000:] for e in errors]
    for seed in (0, 1):
        assert cli_main("walker2d", args(seed, "local")) == 0
        assert_same_map(GridArchive.load(tmp_path / f"local_{seed}" / "map"),
                        GridArchive.load(tmp_path / f"ray_{seed}" / "map"))
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def cluster(workers_at_our_priority):
    """Three Ray nodes of one CPU each on this machine (the head and two more)."""
    from ray.cluster_utils import Cluster

    ray.shutdown()  # the in-process Ray of the tests above
    try:
        nodes = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
        for _ in range(2):
            nodes.add_node(num_cpus=1)
        nodes.wait_for_nodes()
        ray.init(address=nodes.address, log_to_driver=False)
    except Exception as err:  # noqa: BLE001 - whatever keeps Ray's nodes from starting
        pytest.skip(f"ray.cluster_utils.Cluster cannot start here: {err!r}")
    yield nodes
    ray.shutdown()
    nodes.shutdown()


@pytest.mark.slow
def test_a_run_across_nodes_gives_the_same_map_as_the_local_backend(tmp_path, cluster):
    from mmprl_rl.emitters import IsoLineConfig

    # three agent groups on the three nodes, and the children's simulations on three
    # offspring workers beside them
    config = smoke().replace(side_emitters={"iso_line": IsoLineConfig(offspring=4)})
    local = QDLoop(config, out_dir=tmp_path / "local", tensorboard=False)
    local.run(progress=False)
    with RayBackend(config, num_workers=3) as backend:
        assert len(set(backend.worker_nodes())) == 3, "one worker per one-CPU node"
        across = QDLoop(config, out_dir=tmp_path / "across", emitter=on(backend),
                        tensorboard=False)
        across.run(progress=False)
    assert_same_map(local.archive, across.archive)


@pytest.mark.slow
def test_a_node_removed_mid_run_loses_nothing_in_the_map(tmp_path, cluster):
    config = smoke(total_map_updates=24)
    before: dict = {}
    with RayBackend(config, num_workers=2) as backend:
        run = QDLoop(config, out_dir=tmp_path / "run", emitter=on(backend), tensorboard=False)
        head = cluster.head_node.node_id
        victim, node = next((g, n) for g, n in enumerate(backend.worker_nodes()) if n != head)
        doomed = next(n for n in cluster.list_all_nodes() if n.node_id == node)

        def remove_during_next_round(report):
            if report.round == 3:  # after the round-2 checkpoint, one round after it
                before.update(cells(run.archive))
                threading.Timer(0.05, cluster.remove_node, (doomed,)).start()

        with pytest.warns(RuntimeWarning, match=f"worker {victim} .* died"):
            run.run(progress=False, callback=remove_during_next_round)
        assert backend.restarts == 1
        assert node not in backend.worker_nodes()
    assert run.map_updates == config.loop.total_map_updates
    after = cells(run.archive)
    assert before and set(before) <= set(after)
    assert all(after[cell] >= perf for cell, perf in before.items())
