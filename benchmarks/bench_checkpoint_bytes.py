"""Bytes a map-creation run writes to disk, per checkpoint and in all, against its size.

    python -m benchmarks.bench_checkpoint_bytes --domain walker2d --map-updates 480
    python -m benchmarks.bench_checkpoint_bytes --domain hexapod --map-updates 160 \\
        --checkpoint-every 2
    python -m benchmarks.bench_checkpoint_bytes --domain walker2d --against 47fdfb2

Runs the recipe (``recipes/mmprl_<domain>.py --preset demo --backend local``, shortened
with ``--map-updates`` and ``--set loop.checkpoint_every=...``) in a subprocess and reads
the ``write_bytes`` of ``/proc/self/io`` (bytes the process caused to be sent to the
storage layer, memory-mapped writes included) at the end of the run and around every
``QDLoop.checkpoint``. Printed: bytes written by the run, by each checkpoint (first, last,
mean), the final run directory's size (``du -sb``: apparent bytes) and the ratio run
bytes / directory bytes (target: at most 2), and what the last checkpoint holds by part
(map, replay buffers, the rest of ``state.pt``).

``--against REV`` runs the same in a git worktree of commit ``REV`` (its recipe and
library, this interpreter) and prints both and new / old. The runs share the machine:
note its load (``uptime``) beside the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Runs a recipe in this process, counting the bytes written by each checkpoint, and
# writes the counts as JSON to argv[1]; argv[2:] are the recipe's path and arguments.
RUNNER = r"""
import json, runpy, sys, time
from pathlib import Path

def written():
    for line in Path("/proc/self/io").read_text().splitlines():
        if line.startswith("write_bytes:"):
            return int(line.split()[1])
    raise RuntimeError("no write_bytes in /proc/self/io")

from mmprl_rl.qd.loop import QDLoop
checkpoints = []
plain = QDLoop.checkpoint

def counted(self):
    before, start = written(), time.perf_counter()
    try:
        return plain(self)
    finally:
        checkpoints.append({"round": self.round, "bytes": written() - before,
                            "seconds": time.perf_counter() - start})

QDLoop.checkpoint = counted
out, sys.argv = sys.argv[1], sys.argv[2:]
start = written()
code = 0
try:
    runpy.run_path(sys.argv[0], run_name="__main__")
except SystemExit as exit_:
    code = exit_.code or 0
Path(out).write_text(json.dumps({"run_bytes": written() - start, "exit": code,
                                 "checkpoints": checkpoints}))
"""


def _du(path: Path) -> int:
    return int(subprocess.run(["du", "-sb", str(path)], check=True, capture_output=True,
                              text=True).stdout.split()[0])


def _tensor_bytes(obj, path: str = "") -> dict[str, int]:
    """Bytes of the tensors in a nested state, split into replay buffers and the rest."""
    import torch

    if isinstance(obj, torch.Tensor):
        return {("replay" if "replay" in path else "other"): obj.numel() * obj.element_size()}
    items = (obj.items() if isinstance(obj, dict)
             else enumerate(obj) if isinstance(obj, (list, tuple)) else ())
    total: dict[str, int] = {}
    for key, value in items:
        key_path = f"{path}/{key}"
        if key_path.endswith("replay_rng"):
            key_path = key_path[:-len("replay_rng")] + "rng"
        for part, n in _tensor_bytes(value, key_path).items():
            total[part] = total.get(part, 0) + n
    return total


def last_checkpoint_parts(out: Path) -> dict[str, int]:
    """What the run's last checkpoint holds, in bytes by part."""
    import torch

    checkpoints = out / "checkpoints"
    pointer = json.loads((checkpoints / "latest.json").read_text())
    last = checkpoints / pointer["dir"]
    parts = {entry.name: _du(entry) for entry in sorted(last.iterdir())}
    state = torch.load(last / "state.pt", weights_only=False, map_location="cpu")
    inside = _tensor_bytes(state.get("emitter", {}))
    parts["state.pt: replay tensors"] = inside.get("replay", 0)
    parts["state.pt: other tensors"] = inside.get("other", 0)
    for entry in sorted(checkpoints.iterdir()):
        if entry.is_dir() and entry.name != last.name and not entry.name.startswith("."):
            parts[f"checkpoints/{entry.name}"] = _du(entry)
    return parts


def measure(domain: str, *, map_updates: int, checkpoint_every: int, seed: int,
            root: Path = ROOT) -> dict:
    """One run of the recipe of the tree at ``root``; its counts and sizes."""
    with tempfile.TemporaryDirectory(prefix="bench_ckpt_") as tmp:
        out, counts = Path(tmp) / "run", Path(tmp) / "counts.json"
        recipe = root / "recipes" / f"mmprl_{domain}.py"
        cmd = [sys.executable, "-c", RUNNER, str(counts), str(recipe), "--preset", "demo",
               "--backend", "local", "--no-progress", "--seed", str(seed), "--out", str(out),
               "--map-updates", str(map_updates),
               "--set", f"loop.checkpoint_every={checkpoint_every}"]
        env = {**os.environ, "PYTHONPATH": str(root)}
        proc = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True)
        if proc.returncode != 0 or not counts.exists():
            raise RuntimeError(f"the run failed:\n{proc.stderr[-3000:]}")
        result = json.loads(counts.read_text())
        result["dir_bytes"] = _du(out)
        result["map_bytes"] = _du(out / "map")
        result["checkpoints_dir_bytes"] = _du(out / "checkpoints")
        result["last_checkpoint"] = last_checkpoint_parts(out)
        return result


def report(name: str, r: dict) -> None:
    mb = 1e6
    ckpt = [c["bytes"] for c in r["checkpoints"]]
    print(f"{name}:")
    print(f"  run wrote {r['run_bytes'] / mb:.1f} MB; final directory {r['dir_bytes'] / mb:.1f}"
          f" MB (map/ {r['map_bytes'] / mb:.1f} MB, checkpoints/ "
          f"{r['checkpoints_dir_bytes'] / mb:.1f} MB); written / directory = "
          f"{r['run_bytes'] / r['dir_bytes']:.2f}")
    if ckpt:
        print(f"  {len(ckpt)} checkpoints wrote {sum(ckpt) / mb:.1f} MB: first "
              f"{ckpt[0] / mb:.2f} MB, last {ckpt[-1] / mb:.2f} MB, mean "
              f"{sum(ckpt) / len(ckpt) / mb:.2f} MB; mean "
              f"{sum(c['seconds'] for c in r['checkpoints']) / len(ckpt):.2f} s each")
    print("  last checkpoint: " + ", ".join(f"{k} {v / mb:.2f} MB"
                                            for k, v in r["last_checkpoint"].items()))


def _worktree(rev: str) -> Path:
    tree = Path(tempfile.gettempdir()) / f"mmprl_bench_{rev}"
    if not tree.exists():
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), rev],
                       check=True, capture_output=True)
    return tree


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--domain", default="walker2d", choices=["walker2d", "hexapod"])
    parser.add_argument("--map-updates", type=int, default=480,
                        help="the run's budget (walker2d demo: 24 a round, hexapod: 8)")
    parser.add_argument("--checkpoint-every", type=int, default=2, help="rounds")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--against", default=None, metavar="REV",
                        help="also run commit REV (from a git worktree) and compare")
    parser.add_argument("--json", action="store_true", help="print the raw counts too")
    args = parser.parse_args()
    kwargs = {"map_updates": args.map_updates, "checkpoint_every": args.checkpoint_every,
              "seed": args.seed}
    print(f"{args.domain} demo, {args.map_updates} map updates, a checkpoint every "
          f"{args.checkpoint_every} rounds; load {os.getloadavg()[0]:.2f}")
    new = measure(args.domain, **kwargs)
    report("this tree", new)
    if args.json:
        print(json.dumps(new))
    if args.against:
        old = measure(args.domain, root=_worktree(args.against), **kwargs)
        report(args.against, old)
        if args.json:
            print(json.dumps(old))
        def per_checkpoint(r: dict) -> float:
            return sum(c["bytes"] for c in r["checkpoints"]) / max(1, len(r["checkpoints"]))

        print(f"new / old: run bytes {new['run_bytes'] / old['run_bytes']:.3f}, bytes per "
              f"checkpoint (mean) {per_checkpoint(new) / max(1.0, per_checkpoint(old)):.3f}")

if __name__ == "__main__":
    main()
