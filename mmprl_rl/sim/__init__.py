"""Simulations of a domain: TorchRL envs, lockstep evaluation, fresh episodes of a map's
elites, and the seeds of a run's streams.

- :mod:`mmprl_rl.sim.envs`: the domains as TorchRL envs (paper IV-A, IV-B);
- :mod:`mmprl_rl.sim.evaluation`: many actors' episodes in lockstep;
- :mod:`mmprl_rl.sim.reevaluation`: fresh episodes of a map's elites;
- :mod:`mmprl_rl.sim.seeding`: the seeds of a run's named streams.

This package imports nothing itself, so that ``import mmprl_rl.sim.seeding`` stays light.
"""
