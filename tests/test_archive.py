"""Tests of the behaviour-performance map (mmprl_rl.archive, paper Algorithm 1) and of the
atomic writes it is saved with (mmprl_rl.checkpoint)."""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
import signal
import statistics
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from domains.common.descriptors import DescriptorSpace
from mmprl_rl import checkpoint
from mmprl_rl.archive import (
    FORMAT_VERSION,
    AddStatus,
    ArchiveFormatError,
    EmptyArchiveError,
    GridArchive,
    SnapshotLayout,
    qd_score_pyribs,
    qd_score_qdax,
)
from mmprl_rl.archive import io as archive_io
from mmprl_rl.networks import (
    NetworkConfig,
    actor_from_params,
    build_actor,
    build_critic,
    critic_from_params,
    domain_network,
    snapshot_template,
)

# A small network keeps the tests fast; the format does not depend on the sizes.
TINY = NetworkConfig(obs_dim=5, action_dim=2, actor_hidden=(8,), critic_obs_units=6,
                     critic_action_units=3, critic_hidden=(4,))
SPACE6 = DescriptorSpace.uniform("test6", 3, low=[0.0] * 6, high=[1.0] * 6, bins=5)
SPACE2 = DescriptorSpace.uniform("test2", 1, low=[0.0, 0.0], high=[1.0, 1.0], bins=4)


def make_archive(space=SPACE2, net=TINY, **kwargs) -> GridArchive:
    kwargs.setdefault("domain", "walker2d")
    return GridArchive(space, network_config=net, **kwargs)


def random_snapshots(n: int, seed: int, config: NetworkConfig = TINY) -> TensorDict:
    gen = torch.Generator().manual_seed(seed)
    snaps = snapshot_template(config).expand(n).clone()
    for value in snaps.values(include_nested=True, leaves_only=True):
        value.copy_(torch.randn(value.shape, generator=gen))
    return snaps


def centre(space: DescriptorSpace, cell) -> np.ndarray:
    """A raw descriptor that falls in ``cell``."""
    return space.value(np.asarray(cell))


def bits(td: TensorDict) -> list[torch.Tensor]:
    return [td.get(k).contiguous().view(torch.int32) if td.get(k).dtype == torch.float32
            else td.get(k) for k in sorted(td.keys(True, True), key=str)]


def assert_same_snapshots(a: TensorDict, b: TensorDict) -> None:
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for x, y in zip(bits(a), bits(b), strict=True):
        assert torch.equal(x, y)


def assert_same_archive(a: GridArchive, b: GridArchive) -> None:
    assert len(a) == len(b) and a.map_updates == b.map_updates
    ca, cb = a.as_columns(), b.as_columns()
    for key in ca:
        np.testing.assert_array_equal(ca[key], cb[key], err_msg=key)
    for ea, eb in zip(a, b, strict=True):
        assert ea.cell == eb.cell
        assert_same_snapshots(ea.snapshot, eb.snapshot)


# -- adding -------------------------------------------------------------------------------

def test_add_single_enters_only_empty_or_strictly_better():
    archive = make_archive(qd_offset=-10.0)
    snaps = random_snapshots(5, seed=0)
    desc = centre(SPACE2, (1, 2))
    first = archive.add_single(snaps[0], 1.0, desc)
    assert first.status == AddStatus.NEW and first.cell == (1, 2)
    assert first.value == pytest.approx(1.0 - (-10.0))  # new cell: perf - qd_offset
    worse = archive.add_single(snaps[1], 0.5, desc)
    assert worse.status == AddStatus.NOT_ADDED and worse.value == pytest.approx(-0.5)
    equal = archive.add_single(snaps[2], 1.0, desc)
    assert equal.status == AddStatus.NOT_ADDED and equal.value == 0.0
    assert_same_snapshots(archive.snapshot((1, 2)), snaps[0])
    better = archive.add_single(snaps[3], 1.75, desc + 0.01)  # same cell, other raw value
    assert better.status == AddStatus.IMPROVE_EXISTING and better.value == pytest.approx(0.75)
    elite = archive[(1, 2)]
    assert elite.performance == 1.75
    np.testing.assert_array_equal(elite.raw_descriptor, desc + 0.01)
    assert_same_snapshots(elite.snapshot, snaps[3])
    assert len(archive) == 1 and archive.map_updates == 4


def test_replacement_overwrites_its_slot_in_place(tmp_path):
    archive = make_archive(storage="memmap", path=tmp_path / "work", chunk_size=4)
    desc = centre(SPACE2, (3, 0))
    archive.add_single(random_snapshots(1, 0)[0], 0.0, desc)
    files = sorted(p.relative_to(tmp_path) for p in (tmp_path / "work").rglob("*"))
    capacity = archive._storage.capacity
    for i in range(1, 30):
        result = archive.add_single(random_snapshots(1, i)[0], float(i), desc)
        assert result.status == AddStatus.IMPROVE_EXISTING
    assert len(archive) == 1 and archive._storage.capacity == capacity
    assert sorted(p.relative_to(tmp_path) for p in (tmp_path / "work").rglob("*")) == files
    assert_same_snapshots(archive.snapshot((3, 0)), random_snapshots(1, 29)[0])


def test_within_batch_ties_are_sequential_and_deterministic():
    archive = make_archive()
    snaps = random_snapshots(5, seed=1)
    cell = (2, 2)
    desc = np.stack([centre(SPACE2, cell)] * 4 + [centre(SPACE2, (0, 0))])
    result = archive.add(snaps, [1.0, 3.0, 3.0, 2.0, -1.0], desc)
    # Offered one by one: empty -> new; 3 > 1 improves; 3 == 3 is not strictly better.
    np.testing.assert_array_equal(result.status, [2, 1, 0, 0, 2])
    np.testing.assert_allclose(result.value, [1.0, 2.0, 0.0, -1.0, -1.0])
    np.testing.assert_array_equal(result.kept, [False, True, False, False, True])
    assert archive[cell].performance == 3.0
    assert_same_snapshots(archive.snapshot(cell), snaps[1])  # the earliest of the equals
    assert [e.cell for e in archive] == [cell, (0, 0)]  # slots in order of first arrival
    # Against an occupied cell nothing of equal performance enters.
    again = archive.add(random_snapshots(2, seed=2), [3.0, 3.0], desc[:2])
    np.testing.assert_array_equal(again.status, [0, 0])
    assert_same_snapshots(archive.snapshot(cell), snaps[1])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_batched_add_equals_sequential_add_single(seed):
    rng = np.random.default_rng(seed)
    batched, sequential = make_archive(qd_offset=0.5), make_archive(qd_offset=0.5)
    gen_b, gen_s = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    for step in range(6):
        b = int(rng.integers(1, 25))
        snaps = random_snapshots(b, seed=100 * seed + step)
        perf = rng.integers(-3, 4, size=b).astype(float)  # few values: many ties
        desc = rng.uniform(0, 1, size=(b, 2))  # 16 cells: many collisions
        qd_before = batched.stats.qd_score
        result = batched.add(snaps, perf, desc, agent_id=step, wall_time=1.0)
        singles = [sequential.add_single(snaps[i], perf[i], desc[i], agent_id=step,
                                         wall_time=1.0) for i in range(b)]
        np.testing.assert_array_equal(result.status, [s.status for s in singles])
        np.testing.assert_allclose(result.value, [s.value for s in singles])
        added = result.status > 0
        assert batched.stats.qd_score - qd_before == pytest.approx(result.value[added].sum())
        assert_same_archive(batched, sequential)
        sb, ss = batched.sample(5, generator=gen_b), sequential.sample(5, generator=gen_s)
        np.testing.assert_array_equal(sb.cells, ss.cells)
        assert_same_snapshots(sb.snapshots, ss.snapshots)


def test_provenance_is_stored_and_map_updates_count_candidates():
    archive = make_archive()
    desc = np.stack([centre(SPACE2, (0, 1)), centre(SPACE2, (1, 1)), centre(SPACE2, (0, 1))])
    archive.add(random_snapshots(3, 0), [1.0, 2.0, 5.0], desc, agent_id=[4, 5, 6],
                iteration=[10, 11, 12], wall_time=[100.0, 101.0, 102.0])
    first, second = archive.elite((0, 1)), archive.elite((1, 1))
    assert (first.agent_id, first.iteration, first.map_update, first.wall_time) == (
        6, 12, 3, 102.0)
    assert (second.agent_id, second.iteration, second.map_update) == (5, 11, 2)
    before = time.time()
    archive.add_single(random_snapshots(1, 1)[0], 9.0, centre(SPACE2, (3, 3)))
    assert archive.elite((3, 3)).map_update == 4 and archive.elite((3, 3)).wall_time >= before
    assert archive.map_updates == 4 and archive.stats.map_updates == 4


def test_bad_input_is_rejected_and_changes_nothing():
    archive = make_archive()
    archive.add_single(random_snapshots(1, 0)[0], 1.0, centre(SPACE2, (0, 0)))
    snaps = random_snapshots(2, 1)
    desc = np.stack([centre(SPACE2, (1, 1))] * 2)
    with pytest.raises(ValueError, match="finite"):
        archive.add(snaps, [1.0, float("nan")], desc)
    with pytest.raises(ValueError, match="descriptor must have shape"):
        archive.add(snaps, [1.0, 2.0], desc[:, :1])
    with pytest.raises(ValueError, match="batch size"):
        archive.add(snaps, [1.0, 2.0, 3.0], np.concatenate([desc, desc[:1]]))
    other = random_snapshots(2, 1, config=NetworkConfig(obs_dim=6, action_dim=2,
                                                        actor_hidden=(8,), critic_obs_units=6,
                                                        critic_action_units=3,
                                                        critic_hidden=(4,)))
    with pytest.raises(ValueError, match="shape"):
        archive.add(other, [1.0, 2.0], desc)
    with pytest.raises(ValueError, match="dtype"):
        archive.add(snaps.double(), [1.0, 2.0], desc)
    with pytest.raises(ValueError, match="missing"):
        archive.add(snaps.exclude("critic"), [1.0, 2.0], desc)
    with pytest.raises(ValueError, match="agent_id"):
        archive.add(snaps, [1.0, 2.0], desc, agent_id=[1, 2, 3])
    nan_critic = snaps.clone()
    nan_critic[1].get("critic").apply_(lambda t: t.fill_(float("nan")))
    with pytest.raises(ValueError, match=r"candidates \[1\] of 2 have non-finite network "
                                         r"parameters \(NaN or infinity\)"):
        archive.add(nan_critic, [1.0, 2.0], desc)
    inf_actor = random_snapshots(1, 3)[0]
    next(iter(inf_actor.get("actor").values(True, True))).view(-1)[0] = float("inf")
    with pytest.raises(ValueError, match=r"candidates \[0\] of 1"):
        archive.add_single(inf_actor, 1.0, centre(SPACE2, (1, 1)))
    assert len(archive) == 1 and archive.map_updates == 1


# -- sampling -----------------------------------------------------------------------------

def test_sample_is_uniform_over_elites():
    stats = pytest.importorskip("scipy.stats")
    archive = make_archive()
    cells = [(i, j) for i in range(4) for j in range(4)][:13]
    desc = np.stack([centre(SPACE2, c) for c in cells])
    perf = np.linspace(-5, 50, len(cells))  # uniform regardless of performance
    archive.add(random_snapshots(len(cells), 0), perf, desc)
    draws = 6_500
    sample = archive.sample(draws, generator=torch.Generator().manual_seed(1234))
    flat = np.ravel_multi_index(tuple(sample.cells.T), SPACE2.grid_shape)
    counts = np.array([np.sum(flat == np.ravel_multi_index(c, SPACE2.grid_shape))
                       for c in cells])
    assert counts.sum() == draws  # only elites are drawn
    result = stats.chisquare(counts)
    assert result.pvalue > 1e-3, counts
    np.testing.assert_array_equal(sample.performance,
                                  archive.performance_grid()[tuple(sample.cells.T)])


def test_sample_is_reproducible_and_loads_into_actor_and_critic():
    archive = make_archive()
    actors = [build_actor(TINY) for _ in range(3)]
    critics = [build_critic(TINY) for _ in range(3)]
    snaps = torch.stack([TensorDict({"actor": TensorDict.from_module(a),
                                     "critic": TensorDict.from_module(c)}, [])
                         for a, c in zip(actors, critics, strict=True)])
    desc = np.stack([centre(SPACE2, (k, 0)) for k in range(3)])
    archive.add(snaps, [0.0, 1.0, 2.0], desc)
    one = archive.sample(6, generator=torch.Generator().manual_seed(5))
    two = archive.sample(6, generator=torch.Generator().manual_seed(5))
    np.testing.assert_array_equal(one.cells, two.cells)
    assert_same_snapshots(one.snapshots, two.snapshots)
    actor, critic = build_actor(TINY), build_critic(TINY)
    weight = actor.module.body[0].weight
    snap = one.snapshots[0]
    snap["actor"].to_module(actor, inplace=True)
    snap["critic"].to_module(critic, inplace=True)
    assert actor.module.body[0].weight is weight  # in place: optimisers keep working
    k = int(one.cells[0, 0])
    obs = TensorDict({"observation": torch.randn(4, 5)}, [4])
    torch.testing.assert_close(actor(obs.clone())["action"], actors[k](obs.clone())["action"],
                               rtol=0, atol=0)
    act = TensorDict({"observation": torch.randn(4, 5), "action": torch.rand(4, 2)}, [4])
    torch.testing.assert_close(critic(act.clone())["state_action_value"],
                               critics[k](act.clone())["state_action_value"], rtol=0, atol=0)


def test_empty_archive_errors():
    archive = make_archive()
    with pytest.raises(EmptyArchiveError, match="empty"):
        archive.sample(1, generator=torch.Generator())
    with pytest.raises(EmptyArchiveError):
        archive.best()
    with pytest.raises(KeyError, match="empty"):
        archive[(0, 0)]
    stats = archive.stats
    assert stats.num_elites == 0 and stats.coverage == 0.0 and stats.qd_score == 0.0
    assert stats.obj_max is None and stats.obj_std is None and stats.best_cell is None


# -- stats and views ----------------------------------------------------------------------

def test_stats_equal_a_hand_computation():
    archive = make_archive(qd_offset=-2.0)
    cells = [(0, 0), (0, 3), (2, 1), (3, 3), (1, 2)]
    perf = [1.5, -1.0, 4.0, 4.0, 0.25]
    archive.add(random_snapshots(5, 0), perf, np.stack([centre(SPACE2, c) for c in cells]))
    # Replace (0, 3): -1.0 -> 0.5.
    archive.add_single(random_snapshots(1, 1)[0], 0.5, centre(SPACE2, (0, 3)))
    values = [1.5, 0.5, 4.0, 4.0, 0.25]
    s = archive.stats
    assert s.num_elites == 5 and s.num_cells == 16 and s.coverage == 5 / 16
    assert s.qd_score == pytest.approx(sum(v + 2.0 for v in values))  # 20.25
    assert s.qd_score == pytest.approx(20.25)
    assert s.norm_qd_score == pytest.approx(20.25 / 16)
    assert s.obj_max == 4.0 and s.obj_min == 0.25
    assert s.obj_mean == pytest.approx(statistics.fmean(values))
    assert s.obj_std == pytest.approx(statistics.pstdev(values))  # ddof = 0
    q = statistics.quantiles(values, n=4, method="inclusive")  # = numpy's linear
    assert (s.obj_p25, s.obj_p50, s.obj_p75) == pytest.approx(q)
    assert s.obj_p50 == 1.5
    assert s.best_cell == (2, 1) and s.best_performance == 4.0  # first of the two 4.0s
    assert archive.best().cell == (2, 1)
    assert s.map_updates == 6
    # The libraries' conventions: pyribs subtracts its offset, QDax adds its own.
    assert qd_score_pyribs(values, -2.0) == pytest.approx(s.qd_score)
    assert qd_score_qdax(values, 2.0) == pytest.approx(s.qd_score)
    assert json.loads(json.dumps(s.to_dict()))["best_cell"] == [2, 1]


def test_views_iteration_contains_and_networks_from_an_elite():
    archive = make_archive()
    actor, critic = build_actor(TINY), build_critic(TINY)
    snap = TensorDict({"actor": TensorDict.from_module(actor),
                       "critic": TensorDict.from_module(critic)}, [])
    archive.add_single(snap, 3.0, centre(SPACE2, (1, 3)), agent_id=2)
    archive.add(random_snapshots(2, 0), [1.0, 2.0],
                np.stack([centre(SPACE2, (0, 0)), centre(SPACE2, (3, 1))]))
    assert (1, 3) in archive and 7 in archive  # flat index of (1, 3) in a 4x4 grid
    assert (2, 2) not in archive
    with pytest.raises(ValueError, match="outside"):
        (4, 0) in archive  # noqa: B015
    with pytest.raises(ValueError, match="coordinates"):
        (1, 2, 3) in archive  # noqa: B015
    records = archive.as_records()
    assert [r["cell"] for r in records] == [(1, 3), (0, 0), (3, 1)]
    assert records[0]["agent_id"] == 2 and records[0]["performance"] == 3.0
    columns = archive.as_columns()
    assert columns["cell"].shape == (3, 2) and columns["raw_descriptor"].shape == (3, 2)
    elites = list(archive)
    assert [e.performance for e in elites] == [3.0, 1.0, 2.0]
    with pytest.raises(RuntimeError, match="modified"):
        for _ in archive:
            archive.add_single(random_snapshots(1, 3)[0], 9.0, centre(SPACE2, (2, 2)))
    grid = archive.performance_grid()
    assert grid[1, 3] == 3.0 and np.isnan(grid[2, 1]) and np.sum(~np.isnan(grid)) == 4
    policy = actor_from_params(archive.network_config, archive.snapshot((1, 3))["actor"])
    assert not policy.training
    obs = TensorDict({"observation": torch.randn(7, 5)}, [7])
    torch.testing.assert_close(policy(obs.clone())["action"], actor(obs.clone())["action"],
                               rtol=0, atol=0)
    value = critic_from_params(archive.network_config, archive[7].snapshot["critic"])
    inp = TensorDict({"observation": torch.randn(7, 5), "action": torch.rand(7, 2)}, [7])
    torch.testing.assert_close(value(inp.clone())["state_action_value"],
                               critic(inp.clone())["state_action_value"], rtol=0, atol=0)


def test_networks_from_params_refuse_params_that_do_not_fit():
    snap = random_snapshots(1, 0)[0]
    bias = ("module", "body", "0", "bias")
    broadcastable = snap["actor"].clone()
    broadcastable[bias] = torch.zeros(1)  # to_module would broadcast it silently
    with pytest.raises(ValueError, match="other shape or dtype"):
        actor_from_params(TINY, broadcastable)
    with pytest.raises(ValueError, match="missing"):
        actor_from_params(TINY, snap["actor"].exclude(bias))
    with pytest.raises(ValueError, match="unexpected"):
        critic_from_params(TINY, snap["actor"])


def test_as_dataframe_without_pandas_names_the_alternatives(monkeypatch):
    archive = make_archive()
    archive.add_single(random_snapshots(1, 0)[0], 1.0, centre(SPACE2, (0, 0)))
    monkeypatch.setitem(sys.modules, "pandas", None)
    with pytest.raises(ImportError, match="as_columns"):
        archive.as_dataframe()


def test_storage_grows_with_elites_not_cells(tmp_path):
    config = domain_network("walker2d")
    archive = make_archive(SPACE6, config, storage="memmap", path=tmp_path / "w",
                           chunk_size=16)
    archive.add(random_snapshots(3, 0, config), [1.0, 2.0, 3.0],
                np.random.default_rng(0).uniform(size=(3, 6)))
    assert archive.num_cells == 15_625
    assert archive._storage.capacity == 16  # one chunk, not one slot per cell
    on_disk = sum(p.stat().st_size for p in (tmp_path / "w").rglob("*") if p.is_file())
    assert on_disk < 17 * archive.layout.nbytes
    memory = make_archive(SPACE6, config)
    memory.add(random_snapshots(3, 0, config), [1.0, 2.0, 3.0],
               np.random.default_rng(0).uniform(size=(3, 6)))
    assert memory._storage.memory_bytes() <= memory._storage.chunk_size * memory.layout.nbytes
    assert memory._storage.memory_bytes() < 15_625 * memory.layout.nbytes / 5


def test_memmap_storage_path_rules(tmp_path):
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x").write_text("x")
    with pytest.raises(ValueError, match="not empty"):
        make_archive(storage="memmap", path=tmp_path / "busy")
    with pytest.raises(ValueError, match="only used with storage='memmap'"):
        make_archive(storage="memory", path=tmp_path / "new")
    with pytest.raises(ValueError, match="storage must be one of"):
        make_archive(storage="disk")
    archive = make_archive(storage="memmap", path=tmp_path / "work")
    archive.add_single(random_snapshots(1, 0)[0], 1.0, centre(SPACE2, (0, 0)))
    with pytest.raises(ValueError, match="own memmap storage"):
        archive.save(tmp_path / "work" / "inside")


# -- save / load --------------------------------------------------------------------------

def filled_archive(storage="memory", path=None, n_batches=4, chunk_size=5, seed=0):
    archive = make_archive(SPACE6, storage=storage, path=path, chunk_size=chunk_size,
                           config={"preset": "smoke", "seed": seed}, qd_offset=-1.0)
    rng = np.random.default_rng(seed)
    for k in range(n_batches):
        b = 12
        archive.add(random_snapshots(b, seed * 100 + k), rng.normal(size=b),
                    rng.uniform(size=(b, 6)), agent_id=k, iteration=rng.integers(0, 99, b))
    return archive


@pytest.mark.parametrize("storage", ["memory", "memmap"])
@pytest.mark.parametrize("load_as", ["memory", "memmap-cow", "memmap-copy"])
def test_save_load_round_trip_is_bit_exact(tmp_path, storage, load_as):
    archive = filled_archive(storage, tmp_path / "work" if storage == "memmap" else None)
    archive.save(tmp_path / "saved")
    kind = load_as.split("-")[0]
    loaded = GridArchive.load(tmp_path / "saved", expected_domain="walker2d",
                              expected_descriptor_space=SPACE6, storage=kind,
                              storage_path=tmp_path / "copy" if load_as == "memmap-copy"
                              else None, verify=True)
    assert loaded.storage == kind
    assert_same_archive(archive, loaded)
    assert loaded.stats == archive.stats
    assert loaded.config == {"preset": "smoke", "seed": 0} and loaded.qd_offset == -1.0
    assert loaded.network_config == TINY and loaded.descriptor_space == SPACE6
    gen_a, gen_b = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    assert_same_snapshots(archive.sample(4, generator=gen_a).snapshots,
                          loaded.sample(4, generator=gen_b).snapshots)
    # The loaded archive keeps working, and saves again.
    loaded.add(random_snapshots(3, 77), [50.0, 51.0, 52.0],
               np.random.default_rng(5).uniform(size=(3, 6)))
    loaded.save(tmp_path / "saved")
    assert_same_archive(loaded, GridArchive.load(tmp_path / "saved"))


def test_empty_archive_round_trip_and_close(tmp_path):
    archive = make_archive(storage="memmap", config={"note": "empty"})
    work = archive._storage.directory
    archive.save(tmp_path / "saved")
    loaded = GridArchive.load(tmp_path / "saved", storage="memmap")
    assert len(loaded) == 0 and loaded.config == {"note": "empty"} and loaded.map_updates == 0
    loaded.add_single(random_snapshots(1, 0)[0], 1.0, centre(SPACE2, (0, 0)))
    assert len(loaded) == 1
    archive.close()
    assert not work.exists()  # the temporary storage directory is removed
    assert len(GridArchive.load(tmp_path / "saved")) == 0


def test_copy_on_write_load_never_changes_the_saved_files(tmp_path):
    archive = filled_archive()
    root = archive.save(tmp_path / "saved")
    assert root == tmp_path / "saved"
    crcs = {p: zlib.crc32(p.read_bytes()) for p in root.rglob("*") if p.is_file()}
    loaded = GridArchive.load(tmp_path / "saved", storage="memmap")
    best = loaded.best(with_snapshot=False)
    loaded.add_single(random_snapshots(1, 9)[0], best.performance + 1.0, best.raw_descriptor)
    assert_same_snapshots(loaded.snapshot(best.cell), random_snapshots(1, 9)[0])
    assert {p: zlib.crc32(p.read_bytes()) for p in crcs} == crcs
    assert_same_archive(archive, GridArchive.load(tmp_path / "saved"))
    # Saving the copy-on-write archive over the files it maps replaces them whole.
    loaded.save(tmp_path / "saved")
    assert_same_archive(loaded, GridArchive.load(tmp_path / "saved", verify=True))


def test_save_replaces_an_earlier_save_whole_and_leaves_only_the_map(tmp_path):
    archive = filled_archive(chunk_size=5)
    archive.save(tmp_path / "saved")
    before = {p.name for p in (tmp_path / "saved" / "snapshots").iterdir()}
    assert len(before) == 10
    smaller = filled_archive(n_batches=1, chunk_size=5, seed=4)
    smaller.save(tmp_path / "saved")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["saved"]  # no sibling left
    assert sorted(p.name for p in (tmp_path / "saved").iterdir()) == [
        "elites.npz", "meta.json", "snapshots"]
    assert len(list((tmp_path / "saved" / "snapshots").iterdir())) == 3  # 12 elites
    assert_same_archive(smaller, GridArchive.load(tmp_path / "saved", verify=True))
    meta = json.loads((tmp_path / "saved" / "meta.json").read_text())
    assert meta["format_version"] == FORMAT_VERSION == 2
    files = {p.relative_to(tmp_path / "saved").as_posix()
             for p in (tmp_path / "saved").rglob("*") if p.is_file()}
    assert set(meta["files"]) == files - {"meta.json"}  # size and CRC of every other file
    assert meta["files"]["elites.npz"]["crc32"] == zlib.crc32(
        (tmp_path / "saved" / "elites.npz").read_bytes())


def tree_state(root: Path) -> dict[str, tuple[int, int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns,
                                       zlib.crc32(p.read_bytes()) if p.is_file() else 0)
            for p in sorted(root.rglob("*"))}


def saved_copy(tmp_path) -> Path:
    return filled_archive().save(tmp_path / "saved")


def test_load_rejects_other_format_version(tmp_path):
    root = saved_copy(tmp_path)
    meta = json.loads((root / "meta.json").read_text())
    meta["format_version"] = FORMAT_VERSION + 1
    (root / "meta.json").write_text(json.dumps(meta))
    before = tree_state(root)
    with pytest.raises(ArchiveFormatError, match=f"format version {FORMAT_VERSION + 1}"):
        GridArchive.load(root)
    assert tree_state(root) == before


def test_load_rejects_other_domain_and_descriptor_space(tmp_path):
    root = saved_copy(tmp_path)
    before = tree_state(root)
    with pytest.raises(ArchiveFormatError, match="domain 'walker2d', expected 'hexapod'"):
        GridArchive.load(root, expected_domain="hexapod")
    newer = DescriptorSpace.uniform("test6", 4, low=[0.0] * 6, high=[1.0] * 6, bins=5)
    with pytest.raises(ArchiveFormatError, match="descriptor space"):
        GridArchive.load(root, expected_descriptor_space=newer)
    assert tree_state(root) == before


@pytest.mark.parametrize("victim", ["memmap", "elites.npz", "meta.json"])
def test_load_rejects_truncated_files(tmp_path, victim):
    root = saved_copy(tmp_path)
    path = next(root.rglob("*.memmap")) if victim == "memmap" else root / victim
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    before = tree_state(root)
    with pytest.raises(ArchiveFormatError, match="truncated"):
        GridArchive.load(root)
    assert tree_state(root) == before


def test_load_rejects_corruption_missing_files_and_foreign_paths(tmp_path):
    root = saved_copy(tmp_path)
    npz = root / "elites.npz"
    data = bytearray(npz.read_bytes())
    data[len(data) // 2] ^= 0xFF
    npz.write_bytes(bytes(data))
    with pytest.raises(ArchiveFormatError, match="CRC-32"):
        GridArchive.load(root)
    root2 = saved_copy(tmp_path / "b")
    leaf = next(root2.rglob("*.memmap"))
    data = bytearray(leaf.read_bytes())
    data[3] ^= 0x01
    leaf.write_bytes(bytes(data))
    GridArchive.load(root2, verify=False)  # the opt-out checks snapshot files by size only
    with pytest.raises(ArchiveFormatError, match="CRC-32"):
        GridArchive.load(root2)
    leaf.unlink()
    with pytest.raises(ArchiveFormatError, match="missing"):
        GridArchive.load(root2)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "model.pt").write_bytes(b"\x00" * 10)
    with pytest.raises(ArchiveFormatError, match="not an mmprl_rl archive"):
        GridArchive.load(foreign)
    with pytest.raises(ArchiveFormatError, match="refusing to save"):
        filled_archive().save(foreign)
    (foreign / "meta.json").write_text(json.dumps({"magic": "something else"}))
    with pytest.raises(ArchiveFormatError, match="refusing to save"):
        filled_archive().save(foreign)
    assert sorted(p.name for p in foreign.iterdir()) == ["meta.json", "model.pt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b", "foreign", "saved"]
    with pytest.raises(ArchiveFormatError, match="not an mmprl_rl archive"):
        GridArchive.load(foreign)
    with pytest.raises(ArchiveFormatError, match="is a file"):
        GridArchive.load(foreign / "model.pt")
    with pytest.raises(ArchiveFormatError, match="is a file"):
        filled_archive().save(foreign / "model.pt")
    with pytest.raises(FileNotFoundError):
        GridArchive.load(tmp_path / "nowhere")
    (foreign / "meta.json").unlink()
    (foreign / "current.json").write_text(json.dumps({"magic": "something else"}))
    with pytest.raises(ArchiveFormatError, match="not an mmprl_rl archive"):
        GridArchive.load(foreign)


def test_a_changed_meta_json_is_refused_by_its_own_checksum(tmp_path):
    root = saved_copy(tmp_path)
    meta_path = root / "meta.json"
    original = meta_path.read_bytes()
    meta = json.loads(original)
    assert meta["meta_crc32"] == archive_io._meta_checksum(meta)
    # bits of the values a user relies on: a bound of the descriptor space, a grid size
    text = original.decode()
    refused = 0
    for offset in range(0, len(text), max(1, len(text) // 400)):
        flipped = bytearray(original)
        flipped[offset] ^= 0x01
        meta_path.write_bytes(bytes(flipped))
        try:
            GridArchive.load(root)
        except ArchiveFormatError:
            refused += 1
            continue
        # what still loads holds the saved values (a last digit of a long float that
        # parses to the same number), or its checksum's own key was hit, so it reads as a
        # map saved before the checksum
        loaded = json.loads(bytes(flipped))
        assert loaded == meta or "meta_crc32" not in loaded, offset
    assert refused >= 390
    changed = dict(meta, config={**meta.get("config", {}), "edited": True})
    meta_path.write_text(json.dumps(changed))
    with pytest.raises(ArchiveFormatError, match="does not match its own checksum"):
        GridArchive.load(root)
    # a map saved before the checksum loads as before
    meta_path.write_text(json.dumps({k: v for k, v in meta.items() if k != "meta_crc32"}))
    assert len(GridArchive.load(root)) == len(filled_archive())


# -- format version 1 ---------------------------------------------------------------------

V1_MAP = Path(__file__).parent / "data" / "archive_v1"
"""A map saved by the format-1 code (``current.json`` pointer, a version subdirectory,
``.lock``), kept to test that old maps stay loadable; :func:`v1_reference_archive` with
that code made it."""


def v1_reference_archive() -> GridArchive:
    archive = make_archive(SPACE6, chunk_size=5, config={"preset": "v1"}, qd_offset=-1.0)
    rng = np.random.default_rng(11)
    for k in range(2):
        archive.add(random_snapshots(12, 500 + k), rng.normal(size=12),
                    rng.uniform(size=(12, 6)), agent_id=k, iteration=rng.integers(0, 99, 12),
                    wall_time=1000.0 + k)
    return archive


@pytest.mark.parametrize("load_as", ["memory", "memmap"])
def test_format_1_maps_stay_loadable_and_are_replaced_by_a_new_save(tmp_path, load_as):
    root = tmp_path / "old"
    shutil.copytree(V1_MAP, root)
    assert (root / "current.json").exists() and (root / ".lock").exists()
    before = tree_state(root)
    loaded = GridArchive.load(root, expected_domain="walker2d", storage=load_as, verify=True)
    assert tree_state(root) == before
    assert_same_archive(loaded, v1_reference_archive())
    assert loaded.config == {"preset": "v1"} and loaded.qd_offset == -1.0
    loaded.add_single(random_snapshots(1, 3)[0], 99.0, centre(SPACE6, (0,) * 6))
    loaded.save(root)  # the format-1 directory is replaced by a format-2 map
    assert sorted(p.name for p in root.iterdir()) == ["elites.npz", "meta.json", "snapshots"]
    assert_same_archive(GridArchive.load(root), loaded)


@pytest.mark.parametrize("victim", ["current.json", "meta.json", "memmap"])
def test_format_1_truncated_or_bad_pointer_is_rejected(tmp_path, victim):
    root = tmp_path / "old"
    shutil.copytree(V1_MAP, root)
    version = next(p for p in root.iterdir() if p.name.startswith("v"))
    path = {"current.json": root / "current.json", "meta.json": version / "meta.json",
            "memmap": next(version.rglob("*.memmap"))}[victim]
    path.write_bytes(path.read_bytes()[:40])
    with pytest.raises(ArchiveFormatError, match="truncated"):
        GridArchive.load(root)
    (root / "current.json").write_text(json.dumps(
        {"magic": "mmprl_rl.archive", "format_version": 1, "current": "v000009-00000000"}))
    with pytest.raises(ArchiveFormatError, match="missing"):
        GridArchive.load(root)


# -- atomic saves -------------------------------------------------------------------------

@pytest.mark.parametrize("crash_at", ["fill", "fsync", "move-aside", "swap", "window",
                                      "cleanup"])
def test_failure_at_each_save_step_keeps_a_complete_copy(tmp_path, monkeypatch, crash_at):
    root = tmp_path / "saved"
    old = filled_archive(seed=1)
    old.save(root)
    new = filled_archive(seed=2)

    class Crash(Exception):
        pass

    def boom(*args, **kwargs):
        raise Crash(crash_at)

    renames = []
    real_rename = os.rename

    def rename(src, dst):  # fails from the n-th call on
        renames.append((src, dst))
        first_failing = {"move-aside": 1, "swap": 2, "window": 2}[crash_at]
        if len(renames) >= first_failing and not (crash_at == "swap" and len(renames) > 2):
            raise Crash(crash_at)
        real_rename(src, dst)

    if crash_at == "fill":
        monkeypatch.setattr(archive_io, "write_map", boom)
    elif crash_at == "fsync":
        monkeypatch.setattr(checkpoint, "_fsync_tree", boom)
    elif crash_at in ("move-aside", "swap", "window"):
        monkeypatch.setattr(checkpoint.os, "rename", rename)
    else:  # the new copy is in place; deleting the old one fails
        monkeypatch.setattr(checkpoint.shutil, "rmtree",
                            lambda p, **kw: boom() if ".old-" in str(p) else None)
    with pytest.raises(Crash):
        new.save(root)
    monkeypatch.undo()
    if crash_at == "window":  # killed between the renames: only the copy moved aside
        assert not root.exists()
        assert [p.name.startswith(".saved.old-") for p in tmp_path.iterdir()] == [True]
    loaded = GridArchive.load(root, verify=True)
    assert_same_archive(loaded, new if crash_at == "cleanup" else old)
    new.save(root)  # and the next save succeeds and cleans up
    assert_same_archive(GridArchive.load(root), new)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["saved"]


def big_walker_archive(n: int) -> GridArchive:
    config = domain_network("walker2d")
    archive = make_archive(SPACE6, config)
    snaps = snapshot_template(config).expand(n).clone()
    for value in snaps.values(True, True):
        value.normal_()
    cells = np.stack(np.unravel_index(np.arange(n), SPACE6.grid_shape), -1)
    archive.add(snaps, np.arange(n, dtype=float), SPACE6.value(cells))
    return archive


def _save_in_child(archive: GridArchive, root: Path) -> None:
    archive.save(root)
    os._exit(0)


def test_sigkill_during_save_leaves_the_previous_copy_loadable(tmp_path):
    """A forked child saves a ~170 MB archive over a small one and is SIGKILLed mid-save."""
    root = tmp_path / "saved"
    old = filled_archive(seed=3)
    old.save(root)
    big = big_walker_archive(4000)
    context = multiprocessing.get_context("fork")  # inherits the built archive: no imports
    interrupted = 0
    for delay in (0.0, 0.03, 0.1):
        # the debris of an earlier kill is no sign of this save (which clears it first)
        before = {p.name for p in tmp_path.iterdir()}
        child = context.Process(target=_save_in_child, args=(big, root))
        child.start()
        try:
            deadline = time.monotonic() + 30
            while not any(p.name.startswith(".saved.new-") and p.name not in before
                          for p in tmp_path.iterdir()):
                assert time.monotonic() < deadline and child.exitcode is None
                time.sleep(0.0005)
            time.sleep(delay)
            os.kill(child.pid, signal.SIGKILL)
            child.join(timeout=30)
        finally:
            if child.is_alive():
                child.kill()
        assert child.exitcode == -signal.SIGKILL
        loaded = GridArchive.load(root, verify=True)
        if len(loaded) == len(old):
            # the unfinished save left debris: its temporary directory (or, killed between
            # the two renames, the previous copy moved aside)
            assert any(p.name.startswith((".saved.new-", ".saved.old-"))
                       for p in tmp_path.iterdir())
            interrupted += 1
            assert_same_archive(loaded, old)
        else:  # the save completed before the kill: the new copy is whole
            np.testing.assert_array_equal(loaded.as_columns()["cell"],
                                          big.as_columns()["cell"])
            assert_same_snapshots(loaded.snapshot(loaded.best().cell),
                                  big.snapshot(big.best().cell))
            old.save(root)
    assert interrupted >= 2, "the saves were not interrupted: make the archive bigger"
    old.save(root)  # the next save removes the debris
    assert sorted(p.name for p in tmp_path.iterdir()) == ["saved"]
    assert_same_archive(GridArchive.load(root), old)


def test_atomic_write_dir_and_readable_dir(tmp_path):
    target = tmp_path / "d"
    assert checkpoint.readable_dir(target) is None

    def fill(text):
        return lambda d: (d / "f.txt").write_text(text)

    assert checkpoint.atomic_write_dir(target, fill("one")) == target
    checkpoint.atomic_write_dir(target, fill("two"))
    assert (target / "f.txt").read_text() == "two"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]
    with pytest.raises(ZeroDivisionError):
        checkpoint.atomic_write_dir(target, lambda d: (fill("three")(d), 1 / 0))
    assert (target / "f.txt").read_text() == "two"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]  # temp dir removed
    # As left by a write killed between its two renames, plus a killed write's temp dir:
    os.rename(target, tmp_path / ".d.old-0000abcd")
    (tmp_path / ".d.new-12345678").mkdir()
    assert checkpoint.readable_dir(target) == tmp_path / ".d.old-0000abcd"
    checkpoint.atomic_write_dir(target, fill("four"))
    assert checkpoint.readable_dir(target) == target
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]


def test_checkpoint_pointer_moves_only_after_a_complete_checkpoint(tmp_path):
    root = tmp_path / "checkpoints"
    first = checkpoint.write_checkpoint_dir(
        root, "round_1", lambda d: checkpoint.atomic_write_json({"r": 1}, d / "s.json"),
        {"round": 1})
    assert checkpoint.latest_checkpoint(root) == first == root / "round_1"
    assert json.loads((root / "latest.json").read_text()) == {"round": 1, "dir": "round_1"}

    def half(d):
        (d / "s.json").write_text("{")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError, match="killed"):
        checkpoint.write_checkpoint_dir(root, "round_2", half, {"round": 2})
    assert checkpoint.latest_checkpoint(root) == first
    assert sorted(p.name for p in root.iterdir()) == ["latest.json", "round_1"]
    second = checkpoint.write_checkpoint_dir(
        root, "round_2", lambda d: filled_archive().save(d / "map"), {"round": 2})
    assert checkpoint.latest_checkpoint(root) == second and not first.exists()
    assert sorted(p.name for p in second.iterdir()) == ["map"]
    assert len(GridArchive.load(second / "map")) == len(filled_archive())


def test_what_a_killed_rotation_leaves_goes_with_the_next_checkpoint(tmp_path):
    root = tmp_path / "checkpoints"

    def write(name):
        return checkpoint.write_checkpoint_dir(
            root, name, lambda d: checkpoint.atomic_write_json({"n": name}, d / "s.json"),
            {"round": name})

    write("round_1")
    # a kill during the previous checkpoint's deletion, and one between a complete
    # checkpoint and its pointer, each leave a directory nothing points to
    (root / "round_0").mkdir()
    (root / "round_0" / "state.pt").write_bytes(b"half deleted")
    (root / "round_5").mkdir()
    write("round_2")
    assert sorted(p.name for p in root.iterdir()) == ["latest.json", "round_2"]


def test_truncate_metrics_keeps_rows_up_to_the_checkpoint(tmp_path):
    path = tmp_path / "metrics.csv"
    for r in range(1, 6):
        checkpoint.append_metrics_row(path, {"round": r, "x": r * r}, ["round", "x"])
    checkpoint.truncate_metrics(path, last_round=3, fieldnames=["round", "x"])
    assert path.read_text().splitlines() == ["round,x", "1,1", "2,4", "3,9"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.csv"]


def test_layout_with_several_dtypes_round_trips_through_storage(tmp_path):
    from mmprl_rl.archive.storage import SnapshotStorage

    template = TensorDict({"actor": {"w": torch.zeros(3, 2),
                                     "steps": torch.zeros((), dtype=torch.int64)},
                           "critic": {"w": torch.zeros(4, dtype=torch.float64)}}, [])
    layout = SnapshotLayout.from_template(template)
    assert set(layout.groups) == {"float32", "int64", "float64"}
    batch = TensorDict({"actor": {"w": torch.randn(5, 3, 2),
                                  "steps": torch.arange(5, dtype=torch.int64) * 7},
                        "critic": {"w": torch.randn(5, 4, dtype=torch.float64)}}, [5])
    for kind, directory in (("memory", None), ("memmap", tmp_path / "w")):
        storage = SnapshotStorage(layout, kind=kind, directory=directory, chunk_size=2)
        storage.reserve(5)
        slots = np.array([4, 0, 3, 1, 2])
        storage.write(slots, layout.flatten(layout.leaves_of(batch, batch_size=5), None))
        assert_same_snapshots(storage.read(slots), batch)  # row i lives in slots[i]
        assert_same_snapshots(storage.read_one(4), batch[0])


def test_atomic_writes_get_the_mode_a_plain_open_gives_not_the_temporarys(tmp_path):
    # a robot's service running as another user must read policy.json and config.json
    checkpoint.atomic_write_json({"a": 1}, tmp_path / "x.json")
    plain = tmp_path / "plain.json"
    plain.write_text("{}")
    mode = (tmp_path / "x.json").stat().st_mode & 0o777
    assert mode == plain.stat().st_mode & 0o777  # 0644 under the usual umask 022


def test_unknown_entries_are_what_a_writer_of_the_known_names_did_not_make(tmp_path):
    (tmp_path / "config.json").write_text("{}")
    (tmp_path / ".config.json.x1y2.tmp").write_text("")  # a killed atomic write of it
    (tmp_path / ".map.new-abc").mkdir()  # a killed atomic_write_dir of map/
    (tmp_path / ".notes").write_text("a user's hidden file")
    (tmp_path / "notes.txt").write_text("")
    known = {"config.json", "map"}
    assert checkpoint.unknown_entries(tmp_path, known) == [".notes", "notes.txt"]
    assert checkpoint.unknown_entries(tmp_path / "notes.txt", known) == ["notes.txt"]
    assert checkpoint.unknown_entries(tmp_path / "missing", known) == []
