"""M-BOA adaptation on a real robot, one command per step: ``mmprl-adapt`` (``--help``;
docs/real_robot.md)."""

import sys

from mmprl_rl.adaptation.session_cli import main

if __name__ == "__main__":
    sys.exit(main())
