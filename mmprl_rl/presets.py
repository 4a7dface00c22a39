"""The named run configurations of every recipe: one table, one lookup.

``PRESETS[method][domain][name]`` is a :class:`~mmprl_rl.qd.RunConfig`; ``method`` is
``"mmprl"`` (paper Algorithm 1), ``"map_elites"`` (the map-creation baseline) or
``"ddpg"`` (the standalone DDPG adaptation baseline). Every method has ``smoke``
(seconds, for tests), ``demo`` (the default: a useful result on a 2-core laptop) and
``paper`` (the paper's values and budget); MMPRL also has ``quick`` (a first look: a map
worth exploring in about 5 minutes) and ``long`` (about 2 hours on a 2-core laptop). A
recipe's ``--config FILE`` and ``--set key=value`` change any field of the preset it
starts from.
"""

from __future__ import annotations

from mmprl_rl.agents import DDPG_PRESETS
from mmprl_rl.config import ConfigError, lookup
from mmprl_rl.emitters import GaussianConfig, IsoLineConfig, MMPRLConfig, StandaloneDDPGConfig
from mmprl_rl.qd import LoopConfig, RunConfig

__all__ = ["PRESETS", "preset"]

_FAST = DDPG_PRESETS["fast"]
_STAIRS = {"terrain": "stairs"}


def _split(n: int, a: int, b: int) -> tuple[int, ...]:
    return (a,) * (n - n // 2) + (b,) * (n // 2)


def _loop(total: int, *, log: int, checkpoint: int, **reevaluation: int) -> LoopConfig:
    return LoopConfig(total_map_updates=total, log_every=log, checkpoint_every=checkpoint,
                      **reevaluation)


# Smoke runs re-evaluate their two best elites once, at the end, to stay seconds long.
_SMOKE_REEVALUATION = {"reevaluate_top": 2, "reevaluate_episodes": 1}

# Untrained agents' walkers all fall within about 40 steps, and the Walker2D's joint sums
# need hundreds of steps to leave their lowest bins, so a smoke map of the agents alone is
# one cell. Children with a per-parameter step of 1 (near-random networks, whose saturated
# torques fall, stand or lunge in many ways) spread a map of seconds over 20-50 cells
# (docs/map_creation.md, "Smoke maps").
_SMOKE_CHILDREN = IsoLineConfig(offspring=16, iso_sigma=1.0, line_sigma=0.5)


# The Walker2D demo is the long run's first 500 rounds: the same agents and the same 16
# iso+line children a round beside them, one episode each.
_WALKER2D_AGENTS = MMPRLConfig(i_init=_split(8, 900, 1800),
                               ddpg=_FAST.replace(buffer_size=1_000_000))
_WALKER2D_CHILDREN = {"iso_line": IsoLineConfig(offspring=16)}
_HEXAPOD_DEMO_AGENTS = MMPRLConfig(
    i_init=_split(8, 60, 120),
    ddpg=_FAST.replace(buffer_size=200_000, batch_size=64, updates_per_block=100))


PRESETS: dict[str, dict[str, dict[str, RunConfig]]] = {
    "mmprl": {
        "walker2d": {
            "smoke": RunConfig("walker2d", MMPRLConfig(
                num_agents=2, i_init=(2, 3), freq=2, steps_per_iteration=100,
                ddpg=_FAST.replace(updates_per_block=5, batch_size=32, warmup_steps=100,
                                   buffer_size=10_000)),
                side_emitters={"iso_line": _SMOKE_CHILDREN},
                loop=_loop(794, log=1, checkpoint=2, **_SMOKE_REEVALUATION)),
            # The demo's first 70 rounds (1,680 map updates): a first look in about 5
            # minutes, with the final map's 20 best elites re-evaluated (docs/results.md).
            "quick": RunConfig("walker2d", _WALKER2D_AGENTS, side_emitters=_WALKER2D_CHILDREN,
                               loop=_loop(1_680, log=5, checkpoint=10)),
            # 500 rounds of the agents of `long` and 16 iso+line children of the map's
            # elites beside them (12,000 map updates). No agent reaches
            # its I_init in them: a Walker2D agent needs about that long alone to learn
            # to walk. The map's 20 best elites are re-evaluated every 125 rounds.
            "demo": RunConfig("walker2d", _WALKER2D_AGENTS, side_emitters=_WALKER2D_CHILDREN,
                              loop=_loop(12_000, log=5, checkpoint=50, reevaluate_every=125)),
            # 1,800 rounds of the demo's agents and children (43,200 map updates): half
            # the agents start from the map after half of the rounds, half never (the
            # paper's shares of its run: a quarter and a half).
            "long": RunConfig("walker2d", _WALKER2D_AGENTS, side_emitters=_WALKER2D_CHILDREN,
                              loop=_loop(43_200, log=10, checkpoint=50, reevaluate_every=500)),
            "paper": RunConfig("walker2d", MMPRLConfig(save_replay=False),
                               loop=_loop(321_000, log=5, checkpoint=50)),
        },
        "hexapod": {
            "smoke": RunConfig("hexapod", MMPRLConfig(
                num_agents=2, i_init=(2, 3), freq=2, steps_per_iteration=50,
                ddpg=_FAST.replace(updates_per_block=3, batch_size=16, warmup_steps=50,
                                   buffer_size=10_000)),
                side_emitters={"iso_line": _SMOKE_CHILDREN.replace(offspring=8)},
                loop=_loop(22, log=1, checkpoint=2, **_SMOKE_REEVALUATION), task_kwargs=_STAIRS),
            # The demo's agents for 24 iterations each and 16 iso+line children a round
            # beside them (576 map updates): a first look in about 5 minutes. The children
            # gave 202 elites and a 3.1 m stored best by 240 s where the agents alone gave
            # 127 and 2.3 m (seed 1, docs/history.md "A first look in 5 minutes").
            "quick": RunConfig("hexapod", _HEXAPOD_DEMO_AGENTS,
                               side_emitters={"iso_line": IsoLineConfig(offspring=16)},
                               loop=_loop(576, log=2, checkpoint=8),
                               task_kwargs={**_STAIRS, "reward": "gym_ant"}),
            # The hexapod's networks are 150x the Walker2D's (0.5 M parameters an agent):
            # one update of 8 agents at batch 256 took about 0.2 s here, so the demo uses
            # batches of 64 and 100 updates per 1000 steps (docs/map_creation.md).
            # The reward read so that walking pays more than standing (dx as a velocity and
            # Gym Ant's contact cost, docs/hexapod.md "Reward readings"); agents learn alone
            # for a quarter / half of the run before they start from elites.
            "demo": RunConfig("hexapod", _HEXAPOD_DEMO_AGENTS,
                loop=_loop(2_000, log=2, checkpoint=10, reevaluate_every=100),
                task_kwargs={**_STAIRS, "reward": "gym_ant"}),
            # 1,250 iterations an agent (about 2 hours on both cores).
            "long": RunConfig("hexapod", MMPRLConfig(
                i_init=_split(8, 180, 360),
                ddpg=_FAST.replace(buffer_size=500_000, batch_size=64, updates_per_block=100)),
                loop=_loop(10_000, log=5, checkpoint=25, reevaluate_every=250),
                task_kwargs={**_STAIRS, "reward": "gym_ant"}),
            "paper": RunConfig("hexapod", MMPRLConfig(save_replay=False),
                               loop=_loop(61_000, log=5, checkpoint=50), task_kwargs=_STAIRS),
        },
    },
    "map_elites": {
        "walker2d": {
            # Seconds: 4 policies (2 random, 2 mutated), 40 map updates, 100-step episodes.
            "smoke": RunConfig("walker2d", GaussianConfig(
                random_init_policies=2, policies_per_batch=2, max_steps=100),
                loop=_loop(40, log=1, checkpoint=1, **_SMOKE_REEVALUATION)),
            # 6,000 policies = 60,000 map updates; the random phase keeps the paper's share
            # of the budget (4,000 of 32,100 policies = 12.5%): 750 policies.
            "demo": RunConfig("walker2d", GaussianConfig(random_init_policies=750),
                              loop=_loop(60_000, log=1, checkpoint=50)),
            # The paper: 321,000 map updates (MMPRL's stopping point), 4,000 random policies.
            "paper": RunConfig("walker2d", GaussianConfig(),
                               loop=_loop(321_000, log=1, checkpoint=100)),
        },
    },
    "ddpg": {
        # Budgets in map updates = agents x iterations; each iteration is at least one
        # training episode (docs/baselines.md).
        "walker2d": {
            "smoke": RunConfig("walker2d", StandaloneDDPGConfig(
                num_agents=2, steps_per_iteration=100,
                ddpg=_FAST.replace(updates_per_block=5, batch_size=32, warmup_steps=100,
                                   buffer_size=10_000)),
                loop=_loop(8, log=1, checkpoint=2, **_SMOKE_REEVALUATION)),
            # 8 agents x 150 iterations of 1000 steps with the fast DDPG (MMPRL's demo agents).
            "demo": RunConfig("walker2d", StandaloneDDPGConfig(
                ddpg=_FAST.replace(buffer_size=300_000)),
                loop=_loop(8 * 150, log=5, checkpoint=25)),
            # The paper: 30,000 episodes an agent.
            "paper": RunConfig("walker2d", StandaloneDDPGConfig(save_replay=False),
                               loop=_loop(8 * 30_000, log=5, checkpoint=50)),
        },
        "hexapod": {
            "smoke": RunConfig("hexapod", StandaloneDDPGConfig(
                num_agents=2, steps_per_iteration=50,
                ddpg=_FAST.replace(updates_per_block=5, batch_size=16, warmup_steps=50,
                                   buffer_size=10_000)),
                loop=_loop(6, log=1, checkpoint=2, **_SMOKE_REEVALUATION), task_kwargs=_STAIRS),
            "demo": RunConfig("hexapod", StandaloneDDPGConfig(
                ddpg=_FAST.replace(buffer_size=300_000)),
                loop=_loop(8 * 60, log=2, checkpoint=10), task_kwargs=_STAIRS),
            # The paper: 20,000 episodes an agent.
            "paper": RunConfig("hexapod", StandaloneDDPGConfig(save_replay=False),
                               loop=_loop(8 * 20_000, log=5, checkpoint=50),
                               task_kwargs=_STAIRS),
        },
    },
}
"""Per method and domain: ``smoke``, ``demo`` (the default), ``paper``; MMPRL: ``long``."""


def preset(method: str, domain: str, name: str) -> RunConfig:
    """``PRESETS[method][domain][name]``.

    Raises:
        ConfigError: For an unknown method, domain or preset name (the message lists the
            known ones).
    """
    domains = lookup(PRESETS, method, what="method")
    if domain not in domains:
        raise ConfigError(f"no {method} presets for domain {domain!r}; known: "
                          f"{', '.join(sorted(domains))}")
    return lookup(domains[domain], name, what=f"{method} preset for {domain}")
