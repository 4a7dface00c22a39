"""Test-session setup: headless MuJoCo rendering and one torch thread per worker."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

import mmprl_rl  # noqa: E402, F401  (sets MKL_CBWR before torch's first matrix product)

torch.set_num_threads(1)
