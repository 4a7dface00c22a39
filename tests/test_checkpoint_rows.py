"""Checkpoints that write what changed (mmprl_rl/checkpoint_rows.py): the bytes a checkpoint
writes, a round trip, a write killed before its swap, a truncated row file, a checkpoint
of the earlier format, and a recipe SIGKILLed in the middle of writing a checkpoint."""

import json
import os
import shutil
import signal
import subprocess
import sys
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch

from domains.common import load_domain
from mmprl_rl import checkpoint_rows
from mmprl_rl.archive import GridArchive
from mmprl_rl.checkpoint import CheckpointError, latest_checkpoint, write_checkpoint_dir
from mmprl_rl.checkpoint_rows import ROWS_DIR, CheckpointRows, RingRows, RingRowsRef
from mmprl_rl.networks import domain_network, snapshot_template
from mmprl_rl.qd import QDLoop
from tests.small_runs import agents_only

ROOT = Path(__file__).resolve().parents[1]


def _archive() -> GridArchive:
    return GridArchive(load_domain("walker2d").DESCRIPTOR_SPACE,
                       network_config=domain_network("walker2d"), domain="walker2d")


def _offer(archive, n, *, seed, performance=None, descriptor=None):
    gen = torch.Generator().manual_seed(seed)
    snaps = snapshot_template(archive.network_config).expand(n).clone().apply(
        lambda t: torch.randn(t.shape, generator=gen))
    rng = np.random.default_rng(seed)
    perf = rng.normal(size=n) if performance is None else np.asarray(performance, float)
    desc = rng.uniform(0, 400, size=(n, 6)) if descriptor is None else descriptor
    return archive.add(snaps, perf, desc)


def _ring(capacity, written):
    """A ring of ``capacity`` rows after ``written`` writes: row w holds w (two columns)."""
    numbers = torch.arange(written)
    obs = torch.zeros(capacity, 3)
    done = torch.zeros(capacity, 1, dtype=torch.bool)
    obs[numbers % capacity] = numbers.unsqueeze(-1).float().expand(-1, 3)
    done[numbers % capacity] = (numbers % 7 == 0).unsqueeze(-1)
    return RingRows({"obs": obs, "next.done": done}, written=written)


def _held(ring):
    """The rows a ring holds, oldest first, as the stream numbers them."""
    numbers = torch.arange(max(0, ring.written - ring.capacity), ring.written)
    return {k: v[numbers % ring.capacity] for k, v in ring.items()}


def _checkpoint(root, rows, archive, state, name="round"):
    try:
        return write_checkpoint_dir(
            root, name, lambda target: rows.write(target, archive=archive, state=state),
            {}, keep=(ROWS_DIR,))
    finally:
        rows.settle()


def _same_map(a, b):
    assert len(a) == len(b)
    for ea, eb in zip(a, b, strict=True):
        assert ea.cell == eb.cell and ea.performance == eb.performance
        assert (ea.snapshot == eb.snapshot).all()


@pytest.fixture
def pwrites(monkeypatch):
    """Counts the bytes written to row files."""
    counted = []
    real = checkpoint_rows._pwrite

    def counting(fd, data, offset):
        counted.append(data.nbytes)
        real(fd, data, offset)

    monkeypatch.setattr(checkpoint_rows, "_pwrite", counting)
    return counted


def test_checkpoints_of_an_unchanged_map_write_o_small_and_new_rows_once(tmp_path, pwrites):
    archive, root = _archive(), tmp_path / "checkpoints"
    _offer(archive, 20, seed=0)
    n = len(archive)
    ring = _ring(1000, 600)
    rows = CheckpointRows(root)
    _checkpoint(root, rows, archive, {"replay": ring})
    row_bytes = archive.layout.nbytes
    assert sum(pwrites) == len(archive) * row_bytes + 600 * (3 * 4 + 1)
    for _ in range(5):  # nothing changed: nothing written to the row files
        pwrites.clear()
        path = _checkpoint(root, rows, archive, {"replay": ring})
        assert sum(pwrites) == 0
        assert sum(f.stat().st_size for f in path.iterdir()) < 20_000
    # one new elite, one better elite in an occupied cell, ten new transitions
    pwrites.clear()
    cell = archive.as_columns()["raw_descriptor"][:1]
    _offer(archive, 1, seed=1, performance=[99.0], descriptor=cell)
    _offer(archive, 1, seed=2, performance=[99.0], descriptor=np.full((1, 6), 1e6))
    assert len(archive) == n + 1
    _checkpoint(root, rows, archive, {"replay": _ring(1000, 610)})
    assert sum(pwrites) == 2 * row_bytes + 10 * 13
    assert (root / ROWS_DIR / "map.rows").stat().st_size == (n + 2) * row_bytes


def test_a_checkpoint_reads_back_as_written_and_reuses_freed_rows(tmp_path, monkeypatch):
    monkeypatch.setattr(checkpoint_rows, "_SEGMENT_BYTES", 40 * 13)  # 40 rows a segment
    archive, root = _archive(), tmp_path / "checkpoints"
    _offer(archive, 12, seed=0)
    n = len(archive)
    rows = CheckpointRows(root)
    _checkpoint(root, rows, archive, {"a": [1, {"replay": _ring(100, 30)}], "b": "x"})
    cells = archive.as_columns()["raw_descriptor"][:4]
    for seed in (1, 2):  # replace 4 elites twice: the second time into the freed rows
        _offer(archive, 4, seed=seed, performance=[100.0 + seed] * 4, descriptor=cells)
        ring = _ring(100, 250)  # wrapped: rows 150..249 held, in segments 3..6
        _checkpoint(root, rows, archive, {"a": [1, {"replay": ring}], "b": "x"})
    stream = root / ROWS_DIR / "a.1.replay"
    assert sorted(p.name for p in stream.iterdir()) == [f"g0000-{s:08d}.rows"
                                                        for s in range(3, 7)]
    assert (root / ROWS_DIR / "map.rows").stat().st_size == (n + 4) * archive.layout.nbytes
    again = CheckpointRows(root)
    state = again.read_state(latest_checkpoint(root))
    assert state["b"] == "x" and state["a"][0] == 1
    read = state["a"][1]["replay"]
    assert isinstance(read, RingRows) and read.written == 250
    for key, value in _held(ring).items():
        assert torch.equal(_held(read)[key], value)
    restored = _archive()
    again.restore_map(latest_checkpoint(root), restored)
    _same_map(restored, archive)


def test_a_trimmed_ring_ships_only_its_written_rows_and_checkpoints_as_the_full_one(
        tmp_path):
    ring = _ring(100, 30)
    trimmed = checkpoint_rows.trim_rings({"replay": ring})["replay"]
    assert trimmed.capacity == 100 and trimmed.written == 30
    assert {k: v.shape[0] for k, v in trimmed.items()} == {"obs": 30, "next.done": 30}
    full = trimmed.full()
    assert all(torch.equal(full[k], ring[k]) for k in ring)  # zeros where none was written
    wrapped = _ring(100, 250)
    assert wrapped.trimmed() is wrapped and wrapped.full() is wrapped
    with pytest.raises(ValueError, match="capacity 100 with 30 rows written cannot hold 20"):
        RingRows({"obs": torch.zeros(20, 3)}, written=30, capacity=100)
    # a checkpoint of the trimmed ring reads back as the full ring
    archive, root = _archive(), tmp_path / "checkpoints"
    _offer(archive, 5, seed=0)
    _checkpoint(root, CheckpointRows(root), archive, {"replay": trimmed})
    read = CheckpointRows(root).read_state(latest_checkpoint(root))["replay"]
    assert read.capacity == 100 and all(torch.equal(read[k], ring[k]) for k in ring)


def test_a_checkpoint_killed_before_its_swap_leaves_the_previous_one(tmp_path, monkeypatch,
                                                                     pwrites):
    archive, root = _archive(), tmp_path / "checkpoints"
    _offer(archive, 12, seed=0)
    n, size = len(archive), archive.layout.nbytes
    rows = CheckpointRows(root)
    _checkpoint(root, rows, archive, {"replay": _ring(100, 120)})
    cells = archive.as_columns()["raw_descriptor"][:6]
    _offer(archive, 6, seed=1, performance=[50.0] * 6, descriptor=cells)
    _checkpoint(root, rows, archive, {"replay": _ring(100, 250)})  # 6 rows left free
    copy = _archive()
    CheckpointRows(root).restore_map(latest_checkpoint(root), copy)
    # the next checkpoint writes its rows (into the free ones, then past the end) and
    # its stream rows, then dies before latest.json names it
    _offer(archive, 6, seed=2, performance=[60.0] * 6, descriptor=cells)
    _offer(archive, 3, seed=3)

    def killed(*args, **kwargs):
        raise KeyboardInterrupt  # stands in for the kill: nothing after it runs

    fsync_dir = checkpoint_rows._fsync_dir
    monkeypatch.setattr(checkpoint_rows, "_fsync_dir", killed)
    with pytest.raises(KeyboardInterrupt):
        rows.write(tmp_path / "unswapped", archive=archive, state={"replay": _ring(100, 380)})
    monkeypatch.setattr(checkpoint_rows, "_fsync_dir", fsync_dir)
    assert (root / ROWS_DIR / "map.rows").stat().st_size == (n + 9) * size
    resumed = CheckpointRows(root)
    state = resumed.read_state(latest_checkpoint(root))
    for key, value in _held(_ring(100, 250)).items():
        assert torch.equal(_held(state["replay"])[key], value)
    restored = _archive()
    resumed.restore_map(latest_checkpoint(root), restored)
    _same_map(restored, copy)
    # the next checkpoint cuts off what the killed one wrote past the manifest's lengths,
    # and writes no row: the resumed map and buffer are those of the checkpoint in force
    pwrites.clear()
    _checkpoint(root, resumed, restored, state)
    assert (root / ROWS_DIR / "map.rows").stat().st_size == (n + 6) * size
    assert sum(pwrites) == 0


def _smoke(total=12, checkpoint_every=2):
    base = agents_only("walker2d")
    return base.replace(loop=base.loop.replace(total_map_updates=total,
                                               checkpoint_every=checkpoint_every))


def test_a_manifest_past_a_truncated_row_file_is_refused_in_one_line(tmp_path):
    run = QDLoop(_smoke(total=4), out_dir=tmp_path / "run", tensorboard=False)
    run.run(progress=False)
    rows_dir = tmp_path / "run" / "checkpoints" / ROWS_DIR
    streams = sorted(p for p in rows_dir.rglob("*.rows") if p.parent != rows_dir)
    for victim in (rows_dir / "map.rows", streams[0]):
        saved = victim.read_bytes()
        os.truncate(victim, len(saved) - 1)
        with pytest.raises(CheckpointError) as error:
            QDLoop.resume(tmp_path / "run", tensorboard=False)
        message = str(error.value)
        assert str(victim) in message and "truncated" in message and "\n" not in message
        victim.write_bytes(saved)
    QDLoop.resume(tmp_path / "run", tensorboard=False).emitter.close()


def _as_earlier_format(checkpoints: Path) -> None:
    """Rewrites the checkpoint in force as the code before checkpoint_rows wrote it: the
    whole map in ``map/``, the replay buffers inside ``state.pt``."""
    latest = latest_checkpoint(checkpoints)
    rows = CheckpointRows(checkpoints)
    state = rows.read_state(latest)
    archive = _archive()
    rows.restore_map(latest, archive)

    def plain(node):
        if isinstance(node, RingRows):
            out = OrderedDict(node)
            out._metadata = node._metadata
            return out
        if isinstance(node, dict):
            return {k: plain(v) for k, v in node.items()}
        if isinstance(node, list):
            return [plain(v) for v in node]
        return node

    from mmprl_rl.checkpoint import write_file_record

    archive.save(latest / "map")
    (latest / "state.pt").unlink()
    torch.save(plain(state), latest / "state.pt")
    write_file_record(latest / "state.pt")
    for name in ("manifest.json", "elites.npz"):
        (latest / name).unlink()
    shutil.rmtree(checkpoints / ROWS_DIR)


def test_a_checkpoint_of_the_earlier_format_resumes_and_is_then_rewritten(tmp_path):
    whole = QDLoop(_smoke(), out_dir=tmp_path / "whole", tensorboard=False)
    whole.run(progress=False)
    part = QDLoop(_smoke(), out_dir=tmp_path / "part", tensorboard=False)
    for _ in range(3):
        part.step()
    part.checkpoint()
    part.emitter.close()
    _as_earlier_format(tmp_path / "part" / "checkpoints")
    resumed = QDLoop.resume(tmp_path / "part", tensorboard=False)
    assert resumed.round == 3
    resumed.run(progress=False)
    _same_map(resumed.archive, whole.archive)
    latest = latest_checkpoint(tmp_path / "part" / "checkpoints")
    assert (latest / "manifest.json").is_file() and not (latest / "map").exists()
    # a checkpoint that is neither is refused in one line
    (latest / "manifest.json").unlink()
    with pytest.raises(CheckpointError, match="neither a manifest.json nor a map/"):
        QDLoop.resume(tmp_path / "part", tensorboard=False)


def test_a_manifest_of_another_version_is_refused_in_one_line(tmp_path):
    archive, root = _archive(), tmp_path / "checkpoints"
    _offer(archive, 2, seed=0)
    _checkpoint(root, CheckpointRows(root), archive, {})
    manifest = latest_checkpoint(root) / "manifest.json"
    manifest.write_text(json.dumps({**json.loads(manifest.read_text()), "version": 99}))
    with pytest.raises(CheckpointError, match="format version 99; this library reads "
                                              "version 1"):
        CheckpointRows(root)
    assert RingRowsRef("x") == RingRowsRef("x")


# A smoke recipe that SIGKILLs itself in the middle of writing its second checkpoint's
# rows: after the map's rows, during the first replay buffer's (argv: the recipe's args).
_KILLED_RECIPE = r"""
import os, signal, sys
from mmprl_rl import checkpoint_rows
from mmprl_rl.cli import main

written, real = [], checkpoint_rows.CheckpointRows._write_stream

def dies_in_the_second(self, ring, path, streams):
    written.append(1)
    if len(written) == 3:  # two buffers a checkpoint: the second checkpoint's first
        with open(self.rows_dir / "map.rows", "ab") as handle:  # and a torn row past
            handle.write(b"torn")                               # the map's rows
        os.kill(os.getpid(), signal.SIGKILL)
    return real(self, ring, path, streams)

checkpoint_rows.CheckpointRows._write_stream = dies_in_the_second
sys.exit(main("mmprl", sys.argv[1:], domain="walker2d"))
"""


@pytest.mark.slow
def test_a_recipe_killed_while_it_writes_a_checkpoint_resumes_to_the_same_map(tmp_path):
    # the smoke preset's agents and children, cut to 5 rounds (2 + 4 x 18 map updates)
    args = ["--preset", "smoke", "--no-progress", "--backend", "local", "--map-updates", "74",
            "--set", "loop.checkpoint_every=2"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    def recipe(*extra, code=None):
        cmd = ([sys.executable, "-c", code] if code else
               [sys.executable, str(ROOT / "recipes" / "mmprl_walker2d.py")])
        return subprocess.run([*cmd, *args, *extra], capture_output=True, text=True,
                              env=env, cwd=ROOT, timeout=600)

    whole = recipe("--out", str(tmp_path / "whole"))
    assert whole.returncode == 0, whole.stderr[-2000:]
    killed = recipe("--out", str(tmp_path / "killed"), code=_KILLED_RECIPE)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    pointer = json.loads((tmp_path / "killed" / "checkpoints" / "latest.json").read_text())
    assert pointer["round"] == 2  # the first checkpoint is in force
    resumed = recipe("--out", str(tmp_path / "killed"), "--resume")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    _same_map(GridArchive.load(tmp_path / "killed" / "map"),
              GridArchive.load(tmp_path / "whole" / "map"))


def test_the_report_finds_the_map_of_a_run_still_going(tmp_path):
    from mmprl_rl.report.build import load_map
    from mmprl_rl.report.data import find_map

    run = QDLoop(_smoke(total=4), out_dir=tmp_path / "run", tensorboard=False)
    for _ in range(2):
        run.step()
    run.checkpoint()
    run.emitter.close()
    source = find_map(tmp_path / "run")  # no map/ yet: the checkpoint's
    assert source.run_dir == tmp_path / "run"
    assert source.map_dir == latest_checkpoint(tmp_path / "run" / "checkpoints")
    _same_map(load_map(source), run.archive)


def test_a_replay_row_changed_on_disk_is_refused_in_one_line(tmp_path):
    archive, root = _archive(), tmp_path / "checkpoints"
    rows = CheckpointRows(root)
    for written in (90, 180, 250):  # three pieces, the ring wrapped
        _checkpoint(root, rows, archive, {"replay": _ring(100, written)})
    segment = sorted((root / ROWS_DIR / "replay").glob("*.rows"))[-1]
    data = bytearray(segment.read_bytes())
    data[-1] ^= 1
    segment.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="CRC-32") as error:
        CheckpointRows(root).read_state(latest_checkpoint(root))
    assert str(segment) in str(error.value) and "\n" not in str(error.value)
