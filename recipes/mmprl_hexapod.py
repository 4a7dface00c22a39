"""MMPRL map creation for the hexapod: ``mmprl-map --domain hexapod`` (``--help``)."""

import sys

from mmprl_rl.map_cli import main

if __name__ == "__main__":  # the guard torchrl's spawn-based workers need
    sys.exit(main(method="mmprl", domain="hexapod"))
