"""``mmprl-map``: map creation by one of the three methods, on one domain (paper Sec. IV).

::

    mmprl-map                                   # MMPRL on the Walker2D, demo preset
    mmprl-map --domain hexapod --preset smoke   # seconds
    mmprl-map --method map_elites --out runs/me # the map-creation baseline (Sec. IV-E-1)
    mmprl-map --method ddpg                     # standalone DDPG policies (Sec. IV-E-2)
    mmprl-map --out runs/x --resume

``--method`` picks the emitter (``mmprl``, the default; ``map_elites``; ``ddpg``); every
other flag is :func:`mmprl_rl.cli.main`'s (``--help`` lists them). Writes to ``--out``
(default ``runs/<method>_<domain>_<preset>``): ``config.json`` (the resolved
configuration), ``map/``, ``metrics.csv``, ``logs/`` and ``checkpoints/`` (for
``--resume``). This module only sets headless rendering before anything loads MuJoCo and
picks the method, so that the console script and ``recipes/mmprl_<domain>.py`` run the
one command line.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

__all__ = ["METHODS", "main"]

METHODS = ("mmprl", "map_elites", "ddpg")
"""The ``--method`` choices: the keys of :data:`mmprl_rl.presets.PRESETS`."""


def _method_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--method", default="mmprl", choices=METHODS,
                        help="mmprl (default): MMPRL, paper Algorithm 1; map_elites: "
                             "MAP-Elites, the map-creation baseline; ddpg: standalone DDPG "
                             "policies, the adaptation baseline")
    return parser


def main(argv: Sequence[str] | None = None, *, method: str | None = None,
         domain: str | None = None) -> int:
    """Runs map creation with command-line arguments ``argv``; returns 0.

    Keyword Args:
        method: A fixed method (None: chosen by ``--method``).
        domain: A fixed domain (None: chosen by ``--domain``).
    """
    from mmprl_rl.mujoco_gl import prepare_mujoco_gl

    prepare_mujoco_gl()  # headless rendering, a bad value only for renders; before MuJoCo
    parents = []
    if method is None:
        chooser = _method_parser()
        method = chooser.parse_known_args(argv)[0].method
        parents.append(chooser)
    from mmprl_rl.cli import main as run

    return run(method, argv, domain=domain, parents=parents)


if __name__ == "__main__":  # the guard torchrl's spawn-based workers need
    raise SystemExit(main())
