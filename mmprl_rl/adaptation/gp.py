"""M-BOA's Gaussian process on GPyTorch (paper Sec. II-B-2).

The GP lives on the map's elites. Every GP input row is ``[i, x_1, ..., x_d]``: the elite's
integer position ``i`` in the map's arrays (stored as a float64 column, exact up to 2**53)
followed by its descriptor normalised to [0, 1]^d. The kernel sees only the descriptor
columns (``active_dims``); the prior mean reads column 0 and returns the map's performance
of that elite, :math:`\\mathcal{P}(x)`. The same lookup therefore serves training inputs
(tested elites) and candidates.

Model: ``mu_0(x) = P(x)``, ``k(x, y) = s2 * Matern_5/2(||x - y|| / rho)``, observations with
Gaussian noise of variance ``sigma_noise**2``. Nothing is fitted: the paper fixes rho,
sigma_noise and the signal variance ``s2``.

GPyTorch pitfalls handled here (see ``docs/adaptation.md``): float64 throughout (in
float32, 1 + 1e-6 is 8 units in the last place) and a noise constraint of
``GreaterThan(1e-12)`` (the default ``GreaterThan(1e-4)`` refuses 1e-6); hyper-parameters
are set from float64 tensors (GPyTorch converts a Python float to float32 first).

M-BOA conditions on its observations with
:class:`~mmprl_rl.adaptation.posterior.IncrementalPosterior`, which reads this model's
kernel, prior mean and noise; the model itself holds no training data. The tests give it
data and compare GPyTorch's exact prediction with the incremental posterior.
"""

from __future__ import annotations

import gpytorch
import torch
from gpytorch.constraints import GreaterThan
from gpytorch.distributions import MultivariateNormal
from gpytorch.kernels import MaternKernel, ScaleKernel
from gpytorch.likelihoods import GaussianLikelihood
from gpytorch.means import Mean
from torch import Tensor

__all__ = ["MapPriorMean", "MapGP", "gp_inputs", "DTYPE"]

#: GP dtype. float32 cannot represent K + 1e-6 I well enough (see module docstring).
DTYPE = torch.float64


def gp_inputs(descriptors: Tensor) -> Tensor:
    """GP input rows ``[index, descriptor]`` for every elite of a map.

    Args:
        descriptors: ``(N, d)`` descriptors normalised to [0, 1]^d.

    Returns:
        ``(N, 1 + d)`` float64 tensor whose column 0 is ``0, 1, ..., N - 1``.
    """
    descriptors = torch.as_tensor(descriptors, dtype=DTYPE)
    if descriptors.ndim != 2:
        raise ValueError(f"descriptors must have shape (N, d), got {tuple(descriptors.shape)}")
    index = torch.arange(descriptors.shape[0], dtype=DTYPE).unsqueeze(-1)
    return torch.cat([index, descriptors], dim=-1)


class MapPriorMean(Mean):
    """GP prior mean equal to the behaviour-performance map, ``mu_0(x) = P(x)`` (Sec. II-B-2).

    Reads the elite index from column 0 of each input row (see :func:`gp_inputs`) and
    returns that elite's map performance; works for any batch shape.

    Args:
        performance: ``(N,)`` map performance of each elite (in the GP's units).
    """

    def __init__(self, performance: Tensor) -> None:
        super().__init__()
        performance = torch.as_tensor(performance, dtype=DTYPE)
        if performance.ndim != 1:
            raise ValueError(f"performance must have shape (N,), got "
                             f"{tuple(performance.shape)}")
        self.register_buffer("performance", performance)

    def forward(self, x: Tensor) -> Tensor:
        index = x[..., 0]
        lookup = index.long()
        n = self.performance.shape[0]
        if not torch.equal(lookup.to(index.dtype), index) or (
            lookup.numel() and (int(lookup.min()) < 0 or int(lookup.max()) >= n)
        ):
            raise ValueError(f"MapPriorMean: column 0 of the GP inputs must hold integer "
                             f"elite indices in [0, {n}); got values in "
                             f"[{float(index.min())}, {float(index.max())}]")
        return self.performance[lookup]


class MapGP(gpytorch.models.ExactGP):
    """Exact GP over a map's elites with the map as prior mean (paper Sec. II-B-2).

    ``ScaleKernel(MaternKernel(nu=2.5))`` on the descriptor columns with fixed length scale
    and outputscale (signal variance), ``GaussianLikelihood`` with fixed noise variance, all
    float64 and frozen (``requires_grad=False``): the paper fits no hyper-parameters.

    Args:
        descriptors: ``(N, d)`` elite descriptors normalised to [0, 1]^d.
        prior_mean: ``(N,)`` map performance of each elite, in the GP's units.
        lengthscale: Kernel length scale rho.
        noise_std: Observation noise standard deviation sigma_noise (K gets its square).
        signal_variance: Kernel outputscale (prior variance of every elite).

    Attributes:
        inputs: ``(N, 1 + d)`` GP input rows of all elites (:func:`gp_inputs`).
        descriptors: ``(N, d)`` their descriptor columns.
    """

    def __init__(self, descriptors: Tensor, prior_mean: Tensor, *, lengthscale: float,
                 noise_std: float, signal_variance: float = 1.0) -> None:
        inputs = gp_inputs(descriptors)
        d = inputs.shape[-1] - 1
        likelihood = GaussianLikelihood(noise_constraint=GreaterThan(1e-12))
        super().__init__(None, None, likelihood)
        self.mean_module = MapPriorMean(prior_mean)
        if self.mean_module.performance.shape[0] != inputs.shape[0]:
            raise ValueError(f"{inputs.shape[0]} descriptors but "
                             f"{self.mean_module.performance.shape[0]} prior means")
        self.covar_module = ScaleKernel(MaternKernel(nu=2.5, active_dims=tuple(range(1, d + 1))))
        self.register_buffer("inputs", inputs)
        self.register_buffer("descriptors", inputs[:, 1:].contiguous())
        self.to(DTYPE)
        # Pass float64 tensors: GPyTorch turns a Python float into a float32 tensor first,
        # which would make rho = 0.3 become 0.30000001192...
        self.covar_module.base_kernel.lengthscale = torch.tensor(float(lengthscale), dtype=DTYPE)
        self.covar_module.outputscale = torch.tensor(float(signal_variance), dtype=DTYPE)
        self.likelihood.noise = torch.tensor(float(noise_std) ** 2, dtype=DTYPE)
        self.requires_grad_(False)
        self.eval()

    @property
    def num_elites(self) -> int:
        """Number of candidates N."""
        return int(self.inputs.shape[0])

    @property
    def noise_variance(self) -> float:
        """The likelihood's noise variance as GPyTorch will use it."""
        return float(self.likelihood.noise.item())

    def forward(self, x: Tensor) -> MultivariateNormal:
        return MultivariateNormal(self.mean_module(x), self.covar_module(x))

    def cross_covariance(self, index: int) -> Tensor:
        """Prior covariance ``k(x_i, x_index)`` of every elite i with elite ``index``, ``(N,)``.

        Calls the Matern module's ``forward`` on the descriptor columns directly (times the
        outputscale): the same numbers as ``covar_module(inputs, inputs[index])`` without
        the lazy-tensor and ``active_dims`` wrapping, which cost about half of it here.
        """
        x = self.descriptors
        with torch.no_grad():
            k = self.covar_module.base_kernel.forward(x, x[index:index + 1]).squeeze(-1)
            return self.covar_module.outputscale * k
