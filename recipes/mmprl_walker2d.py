"""MMPRL map creation for the walker2d (paper Algorithm 1, Sec. IV).

The Gymnasium-faithful Walker2D on flat ground (paper Sec. IV-A); the paper's map took
321,000 map updates (9 days); the demo preset runs about 30 minutes on 2 cores and `long`
about 2 hours (their budgets: `mmprl_rl.presets`).

    python recipes/mmprl_walker2d.py                    # demo preset (default)
    python recipes/mmprl_walker2d.py --preset smoke     # seconds
    python recipes/mmprl_walker2d.py --preset paper --out runs/paper_walker2d
    python recipes/mmprl_walker2d.py --set emitter.ddpg.batch_size=128
    python recipes/mmprl_walker2d.py --out runs/x --resume

Writes to --out: config.json (the resolved configuration), map/ (the behaviour-performance
map), metrics.csv (one row per logging interval), logs/ (TorchRL CSV and TensorBoard
loggers) and checkpoints/ (the latest checkpoint, for --resume). `--help` lists the rest
(`--config FILE`, `--backend ray`, `--plugin`).
"""

import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; set before MuJoCo loads

from mmprl_rl.cli import main  # noqa: E402

if __name__ == "__main__":  # the guard torchrl's spawn-based workers need
    sys.exit(main("mmprl", domain="walker2d"))
