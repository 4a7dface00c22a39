"""MAP-Elites on the Walker2D, the paper's map-creation baseline (Sec. III-D-1 / IV-E-1).

    python recipes/map_elites_walker2d.py                     # demo preset (default)
    python recipes/map_elites_walker2d.py --preset smoke      # seconds
    python recipes/map_elites_walker2d.py --preset paper --out runs/me_paper
    python recipes/map_elites_walker2d.py --env-steps 6500000 --map-updates 1000000000
    python recipes/map_elites_walker2d.py --set emitter.random_init_policies=100
    python recipes/map_elites_walker2d.py --out runs/x --resume

The same loop as MMPRL's with the Gaussian emitter in place of the DDPG agents. Writes to
--out: config.json, metrics.csv (the same columns as MMPRL's), map/, logs/ and
checkpoints/ (for --resume). With --env-steps the run also stops at that many environment
steps (for a comparison with an MMPRL run at equal simulation budget).
"""

import sys

from mmprl_rl.mujoco_gl import prepare_mujoco_gl

prepare_mujoco_gl()  # before dm_control / mujoco are imported

from mmprl_rl.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main("map_elites", domain="walker2d"))
