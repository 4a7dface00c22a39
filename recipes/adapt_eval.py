"""M-BOA adaptation of a map's robot in damaged or changed scenarios: ``mmprl-adapt-eval``
(``--help``)."""

import sys

from mmprl_rl.adaptation.eval_cli import main

if __name__ == "__main__":
    sys.exit(main())
