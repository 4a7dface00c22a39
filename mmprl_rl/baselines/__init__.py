"""The paper's baselines (Sec. IV-E): what is not an emitter of the QD loop.

The baselines' training runs are emitters of :class:`~mmprl_rl.qd.QDLoop`: MAP-Elites is
:class:`~mmprl_rl.emitters.GaussianEmitter` (paper III-D-1) and the standalone DDPG
policies are :class:`~mmprl_rl.emitters.StandaloneDDPGEmitter` (IV-E-2). Here:

- :mod:`mmprl_rl.baselines.ddpg`: the standalone DDPG policies kept (best, not last), their
  files, and their distances in the damage scenarios (the crosses of Figs. 5 and 8);
- :mod:`mmprl_rl.baselines.compare`: MMPRL vs MAP-Elites at equal budgets (Fig. 3).

See docs/baselines.md.
"""
