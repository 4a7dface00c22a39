"""Time of each ``mmprl-adapt`` command as the operator runs it: a new process each time.

At the robot every step of the adaptation session (docs/real_robot.md) is one program
run, so what a person waits for is the whole process: starting Python, importing what the
command needs, and the command's work. This makes a small walker2d map (random actors; the
map of ``benchmarks/bench_adapt_session.py``), then runs each command
(``recipes/adapt_session.py``, the same program as ``mmprl-adapt``) as a new process
``--repeats`` times and prints the median wall time and the median CPU time (user + sys of
the child, from ``os.wait4``) of each, and both as a ratio to ``python -c pass`` (process
start alone) timed in the same run. The load average before and after is printed too:
on a shared machine the wall times follow the load, the CPU times much less.

Each repeat is a fresh session: ``start``, ``next --no-export``, ``next`` (exports the
elite's actor in both formats), ``next`` again (the export is reused), ``tell``,
``status``, ``undo``, and a bad argument (``tell nan``).

Usage::

    python benchmarks/bench_adapt_commands.py                  # 5 repeats, 12 elites
    python benchmarks/bench_adapt_commands.py --repeats 3 --elites 2500
    python benchmarks/bench_adapt_commands.py --skip-export    # without the two exports
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "adapt_session.py"


def run_process(argv: list[str], *, ok: bool = True) -> tuple[float, float]:
    """Wall and CPU seconds (user + sys) of ``argv`` as a new process.

    Args:
        argv: The command line.
        ok: Whether it must exit with status 0 (else it must fail with status 2).

    Raises:
        RuntimeError: It exited with another status (its output is in the message).
    """
    start = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=ROOT)
    out = proc.stdout.read() if proc.stdout is not None else b""
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != (0 if ok else 2):
        raise RuntimeError(f"{' '.join(argv)} exited with {proc.returncode}:\n"
                           f"{out.decode(errors='replace')}")
    return wall, usage.ru_utime + usage.ru_stime


def adapt(*args: str) -> list[str]:
    """The command line of one ``mmprl-adapt`` command."""
    return [sys.executable, str(RECIPE), *args]


def one_repeat(map_dir: Path, session: Path, *,
               export: bool) -> dict[str, tuple[float, float]]:
    """Every command once on a new session; ``{label: (wall, cpu)}``."""
    s = ["--session", str(session)]
    steps: list[tuple[str, list[str], bool]] = [
        ("python -c pass", [sys.executable, "-c", "pass"], True),
        ("start", adapt("start", "--map", str(map_dir), *s), True),
        ("next --no-export", adapt("next", "--no-export", *s), True),
    ]
    if export:
        steps += [("next (exports both formats)", adapt("next", *s), True),
                  ("next (export reused)", adapt("next", *s), True)]
    steps += [("tell", adapt("tell", "1.0", *s), True),
              ("status", adapt("status", *s), True),
              ("undo", adapt("undo", *s), True),
              ("a bad argument (tell nan)", adapt("tell", "nan", *s), False)]
    return {label: run_process(argv, ok=ok) for label, argv, ok in steps}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=5, help="runs of each command")
    parser.add_argument("--elites", type=int, default=12, help="elites of the map")
    parser.add_argument("--skip-export", action="store_true",
                        help="leave out the two next commands that export")
    ns = parser.parse_args()
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_adapt_session import write_map

    load_before = os.getloadavg()
    times: dict[str, list[tuple[float, float]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        map_dir = write_map(Path(tmp) / "map", ns.elites)
        for i in range(ns.repeats):
            for label, value in one_repeat(map_dir, Path(tmp) / f"s{i}",
                                           export=not ns.skip_export).items():
                times.setdefault(label, []).append(value)
    load_after = os.getloadavg()
    base_wall, base_cpu = (statistics.median(t[k] for t in times["python -c pass"])
                           for k in (0, 1))
    print(f"{ns.elites} elites, {ns.repeats} repeats; load average (1, 5, 15 min) "
          f"{', '.join(f'{x:.2f}' for x in load_before)} before, "
          f"{', '.join(f'{x:.2f}' for x in load_after)} after; {os.cpu_count()} CPUs")
    print("| command | wall (median) | CPU user+sys (median) | wall / python -c pass | "
          "CPU / python -c pass |")
    print("|---|---|---|---|---|")
    rows = []
    for label, values in times.items():
        wall, cpu = (statistics.median(v[k] for v in values) for k in (0, 1))
        rows.append({"command": label, "wall_s": wall, "cpu_s": cpu})
        print(f"| {label} | {wall:.2f} s | {cpu:.2f} s | {wall / base_wall:.1f} | "
              f"{cpu / base_cpu:.1f} |")
    print(json.dumps({"elites": ns.elites, "repeats": ns.repeats, "load_before": load_before,
                      "load_after": load_after, "rows": rows}))


if __name__ == "__main__":
    main()
