"""MMPRL map creation for the hexapod (paper Algorithm 1, Sec. IV).

The 18-DoF hexapod on random stairs (paper Sec. IV-B); the paper's map took 61,000 map
updates (2 weeks); the demo preset runs about 35 minutes on 2 cores and `long` about 2
hours (their budgets: `mmprl_rl.presets`).

    python recipes/mmprl_hexapod.py                    # demo preset (default)
    python recipes/mmprl_hexapod.py --preset smoke     # seconds
    python recipes/mmprl_hexapod.py --preset paper --out runs/paper_hexapod
    python recipes/mmprl_hexapod.py --set emitter.ddpg.batch_size=128
    python recipes/mmprl_hexapod.py --out runs/x --resume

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
    sys.exit(main("mmprl", domain="hexapod"))
