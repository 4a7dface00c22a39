"""MMPRL map creation for the walker2d (paper Algorithm 1, Sec. IV).

    python recipes/mmprl_walker2d.py                    # demo preset (default)
    python recipes/mmprl_walker2d.py --preset smoke     # seconds
    python recipes/mmprl_walker2d.py --preset paper --out runs/paper_walker2d
    python recipes/mmprl_walker2d.py --out runs/x --resume

Writes to --out: config.json (the resolved configuration), map/ (the behaviour-performance
map), metrics.csv (one row per logging interval), logs/ (TorchRL CSV and TensorBoard
loggers) and checkpoints/ (the latest checkpoint, for --resume).
"""

import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; set before MuJoCo loads
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mmprl_rl.map_creation.cli import main  # noqa: E402

if __name__ == "__main__":  # the guard torchrl's spawn-based workers need
    sys.exit(main("walker2d"))
