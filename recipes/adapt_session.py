"""M-BOA adaptation on a real robot, one command per step (paper Sec. II-B-2).

The same program as the ``mmprl-adapt`` console script
(:mod:`mmprl_rl.adaptation.session_cli`)::

    python recipes/adapt_session.py start --map runs/mmprl_walker2d_demo/map --session adapt/L3
    python recipes/adapt_session.py next --session adapt/L3
    python recipes/adapt_session.py tell 1.73 --session adapt/L3
    python recipes/adapt_session.py status --session adapt/L3
    python recipes/adapt_session.py undo --session adapt/L3
    python recipes/adapt_session.py export-best --session adapt/L3 --out best_policy

docs/real_robot.md describes a session.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mmprl_rl.adaptation.session_cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
