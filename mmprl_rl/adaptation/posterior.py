"""Exact GP marginals over a fixed candidate set, updated one observation at a time.

M-BOA evaluates ``mu_t`` and ``sigma_t`` on every elite of the map after every trial
(paper Sec. II-B-2). Recomputing the exact posterior costs O(N t**2) per trial (the solve
``K^-1 K_t*`` with N right-hand sides) plus the N x t kernel block, which is what
GPyTorch's exact prediction does (even restricted to the diagonal of the test
covariance); ``docs/adaptation.md`` has the measured costs.

Because the candidate set (the map) and the kernel are fixed, and each trial adds one
observation at a candidate, the posterior can be extended exactly in O(N t): with the
Cholesky factor ``K_t = L L^T`` keep ``V = L^-1 K_t*`` (t x N) and ``w = L^-1 (y - m)``.
A new observation at candidate j appends one row to L, V and w::

    l = V[:, j]                      # = L^-1 k(X_t, x_j)
    d = sqrt(k(x_j, x_j) + sigma_noise^2 - l.l)
    v = (k(X_*, x_j) - V^T l) / d    # new row of V
    w_new = (y - m(x_j) - l.w) / d
    mu  += w_new * v
    var -= v * v

GPyTorch has no incremental exact posterior for a fixed test set (its fantasy updates
serve new test points, not repeated ones), hence this small hand-written update. All
kernel and prior-mean values still come from the GPyTorch modules of the
:class:`~mmprl_rl.adaptation.gp.MapGP`, and the tests check the result against the paper's
closed form and against GPyTorch's exact prediction of the same model.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from mmprl_rl.adaptation.gp import DTYPE, MapGP

__all__ = ["IncrementalPosterior"]


class IncrementalPosterior:
    """Posterior marginals ``mu_t(x)``, ``sigma_t^2(x)`` of a :class:`MapGP` on all its elites.

    Args:
        model: The GP (its kernel, prior mean and noise are read once).
        capacity: Expected number of observations (storage grows beyond it if needed).
    """

    def __init__(self, model: MapGP, *, capacity: int = 64) -> None:
        self._model = model
        self._inputs = model.inputs
        with torch.no_grad():
            self.prior_mean: Tensor = model.mean_module(self._inputs).clone()
            self.prior_variance: Tensor = model.covar_module(self._inputs, diag=True).clone()
        self._noise = model.noise_variance
        n = model.num_elites
        self._v = torch.empty(max(int(capacity), 1), n, dtype=DTYPE)
        self._w = torch.empty(max(int(capacity), 1), dtype=DTYPE)
        self._t = 0
        self.mean: Tensor = self.prior_mean.clone()
        self.variance: Tensor = self.prior_variance.clone()

    @property
    def num_observations(self) -> int:
        """Number of observations t."""
        return self._t

    def _grow(self) -> None:
        cap = self._v.shape[0]
        self._v = torch.cat([self._v, torch.empty_like(self._v[:cap])])
        self._w = torch.cat([self._w, torch.empty_like(self._w[:cap])])

    def add(self, index: int, value: float) -> None:
        """Conditions the GP on one more observation ``value`` at candidate ``index``.

        Raises:
            IndexError: ``index`` is not a candidate.
            FloatingPointError: The updated covariance lost positive definiteness.
        """
        n = self._inputs.shape[0]
        if not 0 <= index < n:
            raise IndexError(f"candidate index {index} out of range [0, {n})")
        t = self._t
        if t == self._v.shape[0]:
            self._grow()
        k_col = self._model.cross_covariance(index)
        v_old = self._v[:t]
        w_old = self._w[:t]
        ell = v_old[:, index]
        d2 = float(k_col[index]) + self._noise - float(ell @ ell)
        if not d2 > 0.0:
            raise FloatingPointError(f"GP covariance update lost positive definiteness at "
                                     f"observation {t + 1} (d^2={d2:g}); increase sigma_noise")
        d = math.sqrt(d2)
        v_new = (k_col - ell @ v_old) / d
        w_new = (float(value) - float(self.prior_mean[index]) - float(ell @ w_old)) / d
        self._v[t] = v_new
        self._w[t] = w_new
        self._t = t + 1
        self.mean.add_(v_new, alpha=w_new)
        self.variance.sub_(v_new * v_new).clamp_(min=0.0)
