"""GPyTorch's exact prediction of M-BOA's GP: the oracle the incremental posterior is checked
against (tests/test_adaptation.py) and timed against (benchmarks/bench_mboa.py).

:class:`ExactMapGP` is the library's :class:`~mmprl_rl.adaptation.MapGP` given the trials
as GPyTorch training data. Its :meth:`~ExactMapGP.predict_marginals` runs GPyTorch's exact
prediction (Cholesky of K + sigma_noise**2 I) but builds only the diagonal of the test
covariance: GPyTorch's default evaluates the full candidates x candidates covariance
(15,625**2 float64 values, about 2 GB a copy, for the hexapod's map) even when only its
diagonal is read. It does so by overriding ``ExactGP._get_test_prior_mean_and_covariances``,
GPyTorch's private hook for customising the test covariance (present in gpytorch 1.15),
which is why this lives beside the tests and not in the library.
"""

from __future__ import annotations

import gpytorch
import torch
from gpytorch.distributions import MultivariateNormal
from linear_operator.operators import DiagLinearOperator
from torch import Tensor

from mmprl_rl.adaptation import MBOA, MapGP
from mmprl_rl.adaptation.gp import DTYPE

__all__ = ["ExactMapGP", "exact_gp_of"]


class ExactMapGP(MapGP):
    """:class:`~mmprl_rl.adaptation.MapGP` with training data and diagonal-only prediction."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._marginals_only = False

    def set_observations(self, indices: Tensor | list[int], values: Tensor | list[float]
                         ) -> None:
        """Sets the tested elites and their observed performances (GP units).

        Args:
            indices: ``(t,)`` elite indices (repeats allowed); empty clears the data.
            values: ``(t,)`` observed performances.
        """
        indices = torch.as_tensor(indices, dtype=torch.long)
        values = torch.as_tensor(values, dtype=DTYPE)
        if indices.shape != values.shape or indices.ndim != 1:
            raise ValueError(f"indices and values must both have shape (t,), got "
                             f"{tuple(indices.shape)} and {tuple(values.shape)}")
        if indices.numel() == 0:
            self.train_inputs, self.train_targets, self.prediction_strategy = None, None, None
            return
        self.set_train_data(self.inputs[indices], values, strict=False)

    def predict_marginals(self, indices: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Posterior mean and variance ``mu_t``, ``sigma_t**2`` of the latent performance.

        O(N t) memory instead of O(N**2).

        Args:
            indices: Elites to predict (default: all N).

        Returns:
            ``(mean, variance)``, each ``(n,)`` float64.
        """
        x = self.inputs if indices is None else self.inputs[torch.as_tensor(indices)]
        if self.train_inputs is None:  # no data: the prior
            with torch.no_grad():
                return self.mean_module(x), self.covar_module(x, diag=True)
        if not hasattr(gpytorch.models.ExactGP, "_get_test_prior_mean_and_covariances"):
            raise RuntimeError(f"gpytorch {gpytorch.__version__} lacks ExactGP."
                               f"_get_test_prior_mean_and_covariances; need gpytorch >= 1.15")
        self._marginals_only = True
        try:
            with (torch.no_grad(), gpytorch.settings.max_eager_kernel_size(0),
                  gpytorch.settings.max_cholesky_size(10**6), gpytorch.settings.debug(False)):
                posterior = self(x)
                return posterior.mean, posterior.variance
        finally:
            self._marginals_only = False

    def _get_test_prior_mean_and_covariances(self, train_inputs, test_inputs, **kwargs):
        # GPyTorch's hook for "customizing test-set covariance computations". Its default
        # slices the lazy joint covariance and evaluates K(test, test) densely (N x N). For
        # predict_marginals we return only its diagonal: the predictive covariance becomes
        # Diag(k(x, x)) - K_*t K^-1 K_t*, whose diagonal (all we read) is exact.
        if not self._marginals_only:
            return super()._get_test_prior_mean_and_covariances(train_inputs, test_inputs,
                                                                **kwargs)
        (x,) = test_inputs
        (x_train,) = train_inputs
        test_mean = self.mean_module(x)
        test_test = DiagLinearOperator(self.covar_module(x, diag=True))
        test_train = self.covar_module(x, x_train).to_dense()
        return (test_mean, test_test, test_train, x.shape[:-2], torch.Size([x.shape[-2]]),
                MultivariateNormal)


def exact_gp_of(mboa: MBOA) -> ExactMapGP:
    """The exact GP of ``mboa``'s model conditioned on its trials so far (GP units)."""
    gp = mboa.gp
    exact = ExactMapGP(gp.descriptors, gp.mean_module.performance,
                       lengthscale=mboa.config.rho, noise_std=mboa.config.sigma_noise,
                       signal_variance=float(gp.covar_module.outputscale))
    exact.set_observations([t.index for t in mboa.history],
                           [t.performance / mboa.performance_scale for t in mboa.history])
    return exact
