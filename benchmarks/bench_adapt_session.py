"""Time of one ``next`` of the adaptation session, loading included (paper Sec. II-B-2).

On a real robot every command of :class:`mmprl_rl.adaptation.session.AdaptationSession`
is a fresh program run, so a ``next`` pays for everything: read ``session.json``, hash the
map's record files (the fingerprint check), read the cells and performances, build M-BOA,
replay the recorded trials, suggest, and write ``session.json`` atomically. This times
that in one process (``AdaptationSession(dir).next(export=False)`` on a new object, after
``session.json`` is restored to "no pending suggestion"), and once the whole command as a
new process (``recipes/adapt_session.py next --no-export``, Python and torch start-up
included), on synthetic walker2d-shaped maps: 15,625 elites (the full 5^6 grid) and 2,500.
The actors are random (nothing runs them); performance is a smooth bump plus noise.

Usage::

    python benchmarks/bench_adapt_session.py              # 2,500 and 15,625 elites
    python benchmarks/bench_adapt_session.py --quick      # fewer repeats
    python benchmarks/bench_adapt_session.py --elites 2500 --trials 0 10 50
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def write_map(path: Path, num_elites: int, seed: int = 0) -> Path:
    """A walker2d map of ``num_elites`` random actors with a smooth performance bump."""
    import torch
    from tensordict import TensorDict

    from domains.common import load_domain
    from mmprl_rl.archive import GridArchive
    from mmprl_rl.networks import build_actor, build_critic, domain_network

    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    space = load_domain("walker2d").DESCRIPTOR_SPACE
    cfg = domain_network("walker2d")
    archive = GridArchive(space, network_config=cfg, domain="walker2d")
    total = int(np.prod(space.grid_shape))
    flat = rng.choice(total, size=num_elites, replace=False) if num_elites < total \
        else rng.permutation(total)
    cells = np.stack(np.unravel_index(flat, space.grid_shape), axis=-1)
    x = space.normalise_index(cells)
    performance = 20.0 * np.exp(-np.sum((x - 0.7) ** 2, axis=-1) / 0.5) \
        + rng.normal(0, 0.3, num_elites)
    snapshot = TensorDict({"actor": TensorDict.from_module(build_actor(cfg)),
                           "critic": TensorDict.from_module(build_critic(cfg))}).detach()
    archive.add(snapshot.expand(num_elites).clone(), performance, space.value(cells))
    archive.save(path)
    archive.close()
    return path


def prepare(map_dir: Path, session_dir: Path, trials: int) -> bytes:
    """A session with ``trials`` told trials (a damaged landscape) and nothing pending;
    returns its ``session.json``."""
    from mmprl_rl.adaptation.session import SESSION_FILE, AdaptationSession

    session = AdaptationSession.start(map_dir, session_dir, alpha=None,
                                      max_trials=max(trials + 1, 2))
    rng = np.random.default_rng(1)
    for _ in range(trials):
        suggestion = session.next(export=False)
        session.tell(0.3 * suggestion.map_performance + float(rng.normal(0, 0.5)))
    return (session_dir / SESSION_FILE).read_bytes()


def time_next(session_dir: Path, state: bytes, repeats: int) -> list[float]:
    """Seconds of ``AdaptationSession(dir).next(export=False)``, fresh object each time."""
    from mmprl_rl.adaptation.session import SESSION_FILE, AdaptationSession

    times = []
    for _ in range(repeats):
        (session_dir / SESSION_FILE).write_bytes(state)  # no pending: a real next
        start = time.perf_counter()
        AdaptationSession(session_dir).next(export=False)
        times.append(time.perf_counter() - start)
    return times


def time_process(session_dir: Path, state: bytes, repeats: int) -> list[float]:
    """Seconds of the whole command as a new process."""
    from mmprl_rl.adaptation.session import SESSION_FILE

    times = []
    for _ in range(repeats):
        (session_dir / SESSION_FILE).write_bytes(state)
        start = time.perf_counter()
        subprocess.run([sys.executable, str(ROOT / "recipes" / "adapt_session.py"), "next",
                        "--session", str(session_dir), "--no-export"], check=True,
                       capture_output=True)
        times.append(time.perf_counter() - start)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--elites", type=int, nargs="+", default=[2500, 15625])
    parser.add_argument("--trials", type=int, nargs="+", default=[0, 10, 50],
                        help="trials recorded before the timed next")
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    ns = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    repeats, process_repeats = (5, 1) if ns.quick else (20, 3)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in ns.elites:
            map_dir = write_map(Path(tmp) / f"map{n}", n)
            for t in ns.trials:
                session_dir = Path(tmp) / f"s{n}_{t}"
                state = prepare(map_dir, session_dir, t)
                inproc = time_next(session_dir, state, repeats)
                row = {"elites": n, "trials": t,
                       "next_ms_min": 1e3 * min(inproc),
                       "next_ms_median": 1e3 * statistics.median(inproc)}
                if t == ns.trials[-1]:
                    proc = time_process(session_dir, state, process_repeats)
                    row["process_s_median"] = statistics.median(proc)
                rows.append(row)
                print(json.dumps(row), flush=True)
    print("| elites | trials told | next, in process (min / median) | next as a new process |")
    print("|---|---|---|---|")
    for r in rows:
        proc = f"{r['process_s_median']:.2f} s" if "process_s_median" in r else ""
        print(f"| {r['elites']:,} | {r['trials']} | {r['next_ms_min']:.1f} / "
              f"{r['next_ms_median']:.1f} ms | {proc} |")


if __name__ == "__main__":
    main()
