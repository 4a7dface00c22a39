"""The DDPG learner of MMPRL (paper Sec. II-A, III-C, IV-D).

- :class:`DDPGEnsemble`: n independent DDPG agents updated together on stacked parameters
  (one agent is ``num_agents=1``), with TorchRL replay buffers, the
  :class:`NewestEpisodeSampler` and the :class:`ScheduledGaussianNoise` exploration.
- :class:`DDPGConfig` and :data:`DDPG_PRESETS` (``"paper"``, ``"fast"``).
"""

from mmprl_rl.agents.common import TRANSITION_KEYS
from mmprl_rl.agents.config import DDPG_PRESETS, DDPGConfig, ddpg_preset
from mmprl_rl.agents.ensemble import DDPGEnsemble
from mmprl_rl.agents.noise import PAPER_NOISE_STAGES, NoiseSchedule, ScheduledGaussianNoise
from mmprl_rl.agents.replay import NewestEpisodeSampler, forced_counts

__all__ = [
    "DDPG_PRESETS",
    "PAPER_NOISE_STAGES",
    "TRANSITION_KEYS",
    "DDPGConfig",
    "DDPGEnsemble",
    "NewestEpisodeSampler",
    "NoiseSchedule",
    "ScheduledGaussianNoise",
    "ddpg_preset",
    "forced_counts",
]
