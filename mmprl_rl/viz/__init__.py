"""Figures: the paper's curves and boxplots, heatmaps of a map, renders of a walk, and the
comparison of MMPRL with MAP-Elites at equal budgets.

- :mod:`mmprl_rl.viz.plotting`: the paper's figures from logged results (Figs. 3, 5, 7, 8);
- :mod:`mmprl_rl.viz.map_plots`: heatmaps of N-dimensional maps as nested 2-D grids;
- :mod:`mmprl_rl.viz.render`: offscreen time-lapse renders of a policy's walk (Figs. 1, 6);
- :mod:`mmprl_rl.viz.compare`: MMPRL vs MAP-Elites at equal budgets (Fig. 3).

This package imports nothing itself, so that importing one figure module loads only that.
"""
