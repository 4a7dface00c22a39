"""Throughput, save/load time, checksum cost and memory of the behaviour-performance map.

Two maps, each measured in a fresh process (so that its memory can be read on its own):

* ``walker2d``: 2,500 elites (``--walker-elites``; 15,625 fills the grid) of the paper's
  Walker2D actor 40-40-20 and critic 48/16-64-32 (10,557 float32 scalars, 41 KiB an
  elite), in-memory storage.
* ``hexapod``: 2,000 elites (``--hexapod-elites``) of the paper's hexapod networks (actor
  400-400-200, critic 300/100-400-200: 516,321 scalars, 1.97 MiB an elite) on the
  15,625-cell grid, memory-mapped storage.

Measured: batched adds (new cells, then improvements), single adds, Algorithm 1-sized
batches (8 candidates, one per agent), ``sample(8)``, an atomic save, the CRC-32 of all
saved files (the part of the save that the checksums cost), loads (into memory,
copy-on-write memmap, and memmap with ``verify=True``), resident memory (VmRSS, split
into anonymous and file-backed pages) and bytes on disk. Snapshot contents are random
(the timings do not depend on them); a raw write+fsync of 256 MiB gives the disk's speed
for context. The loads read files that the save has just written, i.e. from the page
cache. docs/archive.md records the numbers.

Usage::

    python benchmarks/bench_archive.py            # both maps
    python benchmarks/bench_archive.py --quick    # 500 Walker2D, 100 hexapod elites
    python benchmarks/bench_archive.py --only hexapod --dir /path/on/fast/disk
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


def _status_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return -1


def memory_mib() -> dict[str, float]:
    """Current resident memory of this process (Linux /proc), MiB."""
    return {"rss": _status_kib("VmRSS") / 1024, "anon": _status_kib("RssAnon") / 1024,
            "file": _status_kib("RssFile") / 1024, "peak": _status_kib("VmHWM") / 1024}


def disk_bytes(path: Path) -> tuple[int, int]:
    """(apparent bytes, allocated bytes) of the files under ``path``; links counted once."""
    seen, apparent, allocated = set(), 0, 0
    for p in path.rglob("*"):
        if p.is_file():
            st = p.stat()
            if (st.st_dev, st.st_ino) in seen:
                continue
            seen.add((st.st_dev, st.st_ino))
            apparent += st.st_size
            allocated += st.st_blocks * 512
    return apparent, allocated


def disk_speed(directory: Path, mib: int = 256) -> float:
    """MiB/s of writing ``mib`` MiB and fsync-ing it."""
    path = directory / "speed.bin"
    block = os.urandom(2**20)
    start = time.perf_counter()
    with open(path, "wb") as handle:
        for _ in range(mib):
            handle.write(block)
        handle.flush()
        os.fsync(handle.fileno())
    seconds = time.perf_counter() - start
    path.unlink()
    return mib / seconds


def timed(fn, *args, **kwargs):
    start = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - start


def run_map(name: str, *, n_elites: int, storage: str, batch: int, singles: int,
            directory: str, out: dict) -> None:
    import torch

    torch.set_num_threads(1)
    from domains.common.descriptors import DescriptorSpace
    from mmprl_rl.archive import GridArchive
    from mmprl_rl.archive.io import file_records
    from mmprl_rl.networks import domain_network, snapshot_template

    root = Path(directory)
    config = domain_network(name)
    space = DescriptorSpace.uniform(f"bench_{name}", 1, low=[0.0] * 6, high=[1.0] * 6,
                                    bins=5)
    rng = np.random.default_rng(0)
    mem0 = memory_mib()
    archive = GridArchive(space, network_config=config, domain=name, storage=storage,
                          path=root / "work" if storage == "memmap" else None)
    layout = archive.layout
    pool_size = max(batch, 8)
    pool = snapshot_template(config).expand(pool_size).clone()
    for value in pool.values(True, True):
        value.normal_()
    res: dict = {"map": name, "storage": storage, "elites": n_elites,
                 "elite_bytes": layout.nbytes, "scalars": layout.numel,
                 "chunk_size": archive._storage.chunk_size}

    # Batched adds into new cells: one candidate per cell, cells in a random order.
    cells = rng.permutation(archive.num_cells)[:n_elites]
    coords = np.stack(np.unravel_index(cells, space.grid_shape), -1)
    descriptors = space.value(coords)
    start = time.perf_counter()
    for lo in range(0, n_elites, batch):
        hi = min(lo + batch, n_elites)
        archive.add(pool[: hi - lo], rng.normal(size=hi - lo), descriptors[lo:hi])
    res["fill_s"] = time.perf_counter() - start
    res["fill_batched_per_s"] = n_elites / res["fill_s"]
    res["fill_batch"] = batch
    assert len(archive) == n_elites

    # Batched improvements: every candidate beats its (random, distinct) cell.
    m = min(n_elites, 4 * batch)
    start = time.perf_counter()
    for _ in range(0, m, batch):
        pick = rng.choice(n_elites, size=batch, replace=False)
        archive.add(pool[:batch], 100.0 + rng.random(batch), descriptors[pick])
    res["improve_batched_per_s"] = (m // batch * batch) / (time.perf_counter() - start)

    # Algorithm 1-sized batches: 8 candidates (one per agent), random cells, random perf.
    rounds = max(1, singles // 8)
    start = time.perf_counter()
    for _ in range(rounds):
        pick = rng.integers(0, n_elites, size=8)
        archive.add(pool[:8], 100.0 + 10 * rng.random(8), descriptors[pick])
    res["batch8_per_s"] = rounds * 8 / (time.perf_counter() - start)

    # Single adds (half of them improve their cell).
    start = time.perf_counter()
    for k in range(singles):
        archive.add_single(pool[k % pool_size], 105.0 + 10 * rng.random(),
                           descriptors[rng.integers(0, n_elites)])
    res["single_per_s"] = singles / (time.perf_counter() - start)

    gen = torch.Generator().manual_seed(0)
    start = time.perf_counter()
    for _ in range(20):
        archive.sample(8, generator=gen)
    res["sample8_ms"] = (time.perf_counter() - start) / 20 * 1e3
    start = time.perf_counter()
    archive._stats = None  # time a fresh computation, not the cache
    assert archive.stats.num_elites == n_elites
    res["stats_ms"] = (time.perf_counter() - start) * 1e3
    res["memory_after_fill_mib"] = {k: v - mem0.get(k, 0) if k != "peak" else v
                                    for k, v in memory_mib().items()}
    if storage == "memmap":
        res["work_dir_bytes"] = disk_bytes(root / "work")

    # An atomic save (written, checksummed, fsynced, swapped in), then over itself.
    saved = root / "saved"
    _, res["save_s"] = timed(archive.save, saved)
    _, res["save_over_previous_s"] = timed(archive.save, saved)
    res["saved_bytes"] = disk_bytes(saved)
    files = sorted(p for p in saved.rglob("*") if p.is_file())
    _, res["crc_all_files_s"] = timed(file_records, saved, files)
    reference = archive.sample(4, generator=torch.Generator().manual_seed(1))
    if storage == "memmap":
        archive._storage.close()
    del archive

    before = memory_mib()
    loaded, res["load_cow_memmap_s"] = timed(GridArchive.load, saved, storage="memmap",
                                             verify=False)
    again = loaded.sample(4, generator=torch.Generator().manual_seed(1))
    assert (again.snapshots == reference.snapshots).all()
    res["memory_after_cow_load_mib"] = {k: v - before[k] for k, v in memory_mib().items()
                                        if k != "peak"}
    del loaded, again
    if res["saved_bytes"][0] < 2**30 or os.environ.get("BENCH_LOAD_MEMORY"):
        before = memory_mib()
        loaded, res["load_memory_s"] = timed(GridArchive.load, saved, storage="memory",
                                             verify=False)
        res["memory_after_memory_load_mib"] = {k: v - before[k]
                                               for k, v in memory_mib().items() if k != "peak"}
        del loaded
    _, res["load_memmap_verify_s"] = timed(GridArchive.load, saved, storage="memmap",
                                           verify=True)
    res["verify_mib_per_s"] = res["saved_bytes"][0] / 2**20 / res["load_memmap_verify_s"]
    res["peak_rss_mib"] = memory_mib()["peak"]
    out.update(res)


def _child(kwargs: dict, queue) -> None:
    out: dict = {}
    run_map(**kwargs, out=out)
    queue.put(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="small maps (a smoke run)")
    parser.add_argument("--walker-elites", type=int, default=2500)
    parser.add_argument("--hexapod-elites", type=int, default=2000)
    parser.add_argument("--only", choices=["walker2d", "hexapod"], default=None)
    parser.add_argument("--dir", default=None, help="where to write (default: a temp dir)")
    parser.add_argument("--json", default=None, help="also write the numbers to this file")
    args = parser.parse_args()
    plans = {
        "walker2d": dict(name="walker2d", n_elites=500 if args.quick else args.walker_elites,
                         storage="memory", batch=256, singles=500 if args.quick else 2000),
        "hexapod": dict(name="hexapod", n_elites=100 if args.quick else args.hexapod_elites,
                        storage="memmap", batch=8, singles=100 if args.quick else 400),
    }
    base = Path(tempfile.mkdtemp(prefix="bench-archive-", dir=args.dir))
    results = {"disk_write_fsync_mib_per_s": disk_speed(base)}
    print(f"disk: write+fsync {results['disk_write_fsync_mib_per_s']:.0f} MiB/s ({base})")
    ctx = mp.get_context("spawn")
    try:
        for key, plan in plans.items():
            if args.only and key != args.only:
                continue
            directory = base / key
            directory.mkdir()
            queue = ctx.Queue()
            proc = ctx.Process(target=_child, args=(dict(plan, directory=str(directory)),
                                                    queue))
            proc.start()
            res = queue.get()
            proc.join()
            shutil.rmtree(directory, ignore_errors=True)
            results[key] = res
            report(res)
    finally:
        shutil.rmtree(base, ignore_errors=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))


def report(r: dict) -> None:
    mib = 2**20
    print(f"\n== {r['map']}: {r['elites']:,} elites, storage={r['storage']}, "
          f"{r['scalars']:,} scalars = {r['elite_bytes'] / 1024:.1f} KiB an elite, "
          f"chunks of {r['chunk_size']} elites")
    print(f"add, new cells, batches of {r['fill_batch']}: {r['fill_batched_per_s']:,.0f} "
          f"candidates/s (fill {r['fill_s']:.2f} s)")
    print(f"add, improvements, batches of {r['fill_batch']}: "
          f"{r['improve_batched_per_s']:,.0f} candidates/s")
    print(f"add, batches of 8 (one per agent): {r['batch8_per_s']:,.0f} candidates/s")
    print(f"add_single: {r['single_per_s']:,.0f} candidates/s")
    print(f"sample(8): {r['sample8_ms']:.2f} ms; stats: {r['stats_ms']:.2f} ms")
    mem = r["memory_after_fill_mib"]
    print(f"memory after fill: +{mem['rss']:.0f} MiB RSS (+{mem['anon']:.0f} anonymous, "
          f"+{mem['file']:.0f} file-backed)")
    if "work_dir_bytes" in r:
        print(f"memmap work dir: {r['work_dir_bytes'][1] / mib:.0f} MiB on disk")
    print(f"save: {r['save_s']:.2f} s, {r['saved_bytes'][1] / mib:.0f} MiB on disk; over the "
          f"previous save: {r['save_over_previous_s']:.2f} s; of which CRC-32 of all files: "
          f"{r['crc_all_files_s']:.2f} s")
    cow = r["memory_after_cow_load_mib"]
    print(f"load, copy-on-write memmap: {r['load_cow_memmap_s']:.3f} s "
          f"(+{cow['anon']:.0f} MiB anonymous); with verify=True: "
          f"{r['load_memmap_verify_s']:.2f} s ({r['verify_mib_per_s']:.0f} MiB/s)")
    if "load_memory_s" in r:
        mm = r["memory_after_memory_load_mib"]
        print(f"load into memory: {r['load_memory_s']:.2f} s (+{mm['anon']:.0f} MiB anonymous)")
    print(f"peak RSS of the process: {r['peak_rss_mib']:.0f} MiB")


if __name__ == "__main__":
    main()
