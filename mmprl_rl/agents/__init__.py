"""DDPG agents of MMPRL (paper Sec. II-A, III-C, IV-D) built from TorchRL parts.

- :class:`DDPGAgent`: one agent (TorchRL DDPGLoss, SoftUpdate, Adam, ReplayBuffer with the
  :class:`NewestEpisodeSampler`, :class:`ScheduledGaussianNoise`), trained through a TorchRL
  Collector by :func:`train_ddpg`.
- :class:`DDPGEnsemble`: n independent agents updated together on stacked parameters
  (what map creation uses).
- :class:`DDPGConfig` and :data:`DDPG_PRESETS` (``"paper"``, ``"fast"``).
"""

from mmprl_rl.agents.config import DDPG_PRESETS, DDPGConfig, ddpg_preset
from mmprl_rl.agents.ddpg import TRANSITION_KEYS, DDPGAgent, TrainResult, train_ddpg
from mmprl_rl.agents.ensemble import DDPGEnsemble
from mmprl_rl.agents.noise import PAPER_NOISE_STAGES, NoiseSchedule, ScheduledGaussianNoise
from mmprl_rl.agents.replay import NewestEpisodeSampler, forced_counts

__all__ = [
    "DDPG_PRESETS",
    "PAPER_NOISE_STAGES",
    "TRANSITION_KEYS",
    "DDPGAgent",
    "DDPGConfig",
    "DDPGEnsemble",
    "NewestEpisodeSampler",
    "NoiseSchedule",
    "ScheduledGaussianNoise",
    "TrainResult",
    "ddpg_preset",
    "forced_counts",
    "train_ddpg",
]
