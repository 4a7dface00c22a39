"""The paper's baselines (Sec. IV-E): MAP-Elites map creation and standalone DDPG policies.

- :mod:`mmprl_rl.baselines.map_elites`: MAP-Elites on the same archive, descriptor and
  evaluation code as MMPRL (paper III-D-1);
- :mod:`mmprl_rl.baselines.ddpg`: eight standalone DDPG agents, each keeping its best
  policy rather than its last (paper IV-E-2);
- :mod:`mmprl_rl.baselines.compare`: MMPRL vs MAP-Elites at equal budgets (Fig. 3).

See docs/baselines.md.
"""
