"""Tests of M-BOA (paper Sec. II-B-2): GP posterior, acquisition, stopping rule, ask/tell.

The posterior M-BOA computes incrementally is checked against the paper's closed form in
numpy and against GPyTorch's exact prediction of the same model (tests/mboa_oracle.py).
"""

from __future__ import annotations

import itertools
import math

import gpytorch
import numpy as np
import pytest
import torch

from mmprl_rl.adaptation import (
    MBOA,
    PRESETS,
    MapGP,
    MBOAConfig,
    MBOAStateError,
    Trial,
    run_adaptation,
)
from tests.mboa_oracle import ExactMapGP, exact_gp_of

torch.set_num_threads(1)


# --------------------------------------------------------------------------- helpers
def matern52(a: np.ndarray, b: np.ndarray, rho: float) -> np.ndarray:
    """Matern 5/2 written out by hand: (1 + sqrt5 r + 5/3 r^2) exp(-sqrt5 r), r = |a-b|/rho."""
    r = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)) / rho
    return (1.0 + math.sqrt(5.0) * r + 5.0 / 3.0 * r**2) * np.exp(-math.sqrt(5.0) * r)


def closed_form(x, prior, obs_idx, obs_y, *, rho, sigma_noise):
    """The paper's mu_t and sigma_t^2 (Sec. II-B-2), unit signal variance, numpy only."""
    xt = x[obs_idx]
    big_k = matern52(xt, xt, rho) + sigma_noise**2 * np.eye(len(obs_idx))
    k = matern52(x, xt, rho)  # (N, t): row i is k(x_i)^T
    mu = prior + k @ np.linalg.solve(big_k, np.asarray(obs_y) - prior[obs_idx])
    var = 1.0 - np.einsum("nt,tn->n", k, np.linalg.solve(big_k, k.T))
    return mu, var


def random_map(seed: int, n: int, d: int = 6, bins: int = 5):
    """n distinct random cells of a bins^d grid (normalised) and random performances."""
    rng = np.random.default_rng(seed)
    cells = rng.choice(bins**d, size=n, replace=False)
    index = np.stack(np.unravel_index(cells, (bins,) * d), axis=-1)
    return index / (bins - 1), rng.uniform(0.0, 10.0, size=n), rng


# --------------------------------------------------------------------------- the GP
def test_mboa_keeps_each_observation_once_and_its_gp_holds_no_data():
    x, p, rng = random_map(13, 40)
    mboa = MBOA(x, p, alpha=None, max_trials=5)
    first = mboa.suggest()
    assert isinstance(first, Trial) and first.performance is None and mboa.pending is first
    for _ in range(5):
        mboa.observe(float(p[mboa.suggest().index] * rng.uniform(0.2, 1.2)))
    assert mboa.gp.train_inputs is None and mboa.gp.train_targets is None
    assert all(isinstance(t, Trial) and t.performance is not None for t in mboa.history)
    assert mboa.best in mboa.history  # the record itself, not a copy
    assert mboa.best.performance == max(t.performance for t in mboa.history)
    assert [t.trial for t in mboa.history] == [1, 2, 3, 4, 5]
    with pytest.raises(ValueError, match="shape"):
        ExactMapGP(torch.as_tensor(x), torch.as_tensor(p), lengthscale=0.3,
                   noise_std=1e-3).set_observations([0, 1], [1.0])


def test_gp_is_float64_with_noise_1e_minus_6():
    x, p, _ = random_map(0, 20)
    gp = MapGP(torch.as_tensor(x), torch.as_tensor(p), lengthscale=0.3, noise_std=1e-3)
    assert gp.covar_module.outputscale.dtype == torch.float64
    assert gp.noise_variance == pytest.approx(1e-6, rel=1e-12)
    assert float(gp.covar_module.base_kernel.lengthscale) == pytest.approx(0.3, rel=1e-12)
    assert float(gp.covar_module.outputscale) == pytest.approx(1.0, rel=1e-12)
    assert not any(param.requires_grad for param in gp.parameters())
    with torch.no_grad():
        ref = gp.covar_module(gp.inputs, gp.inputs[4:5]).to_dense().squeeze(-1)
    torch.testing.assert_close(gp.cross_covariance(4), ref, rtol=0, atol=1e-15)
    np.testing.assert_allclose(ref.numpy(), matern52(x, x[4:5], 0.3)[:, 0], rtol=0, atol=1e-14)


@pytest.mark.parametrize("scale", [1.0, None, 3.7])
def test_posterior_equals_paper_closed_form(scale):
    x, p, rng = random_map(1, 60)
    rho, sn = 0.3, 1e-3
    mboa = MBOA(x, p, rho=rho, sigma_noise=sn, alpha=None, performance_scale=scale,
                allow_repeats=False)
    for _ in range(4):
        s = mboa.suggest()
        mboa.observe(float(p[s.index] * rng.uniform(0.2, 1.2)))
    obs_idx = [o.index for o in mboa.history]
    obs_y = np.array([o.performance for o in mboa.history])
    c = mboa.performance_scale
    assert c == (np.abs(p).max() if scale is None else scale)
    mu_ref, var_ref = closed_form(x, p / c, obs_idx, obs_y / c, rho=rho, sigma_noise=sn)
    mu_ref, sd_ref = mu_ref * c, np.sqrt(np.clip(var_ref, 0.0, None)) * c

    mu, sd = (t.numpy() for t in mboa.posterior())  # the incremental O(N t) update
    np.testing.assert_allclose(mu, mu_ref, rtol=0, atol=1e-9 * c)
    np.testing.assert_allclose(sd**2, sd_ref**2, rtol=0, atol=1e-9 * c**2)

    exact = exact_gp_of(mboa)
    gp_mu, gp_var = exact.predict_marginals()  # GPyTorch, diagonal-only test covariance
    np.testing.assert_allclose(gp_mu.numpy() * c, mu_ref, rtol=0, atol=1e-9 * c)
    np.testing.assert_allclose(gp_var.numpy() * c**2, sd_ref**2, rtol=0, atol=1e-9 * c**2)

    with torch.no_grad():  # GPyTorch's default path (full N x N test covariance)
        full = exact(exact.inputs)
        np.testing.assert_allclose(full.mean.numpy() * c, mu_ref, rtol=0, atol=1e-9 * c)
        np.testing.assert_allclose(full.variance.numpy() * c**2, sd_ref**2, rtol=0,
                                   atol=1e-9 * c**2)
    # The tested elites are pinned to their observations (noise 1e-6 relative).
    np.testing.assert_allclose(mu[obs_idx], obs_y, rtol=0, atol=1e-4 * c)


@pytest.mark.parametrize(("sigma_noise", "atol"), [(1e-3, 1e-7), (1e-6, 1e-3)])
def test_posterior_with_a_repeated_elite_matches_closed_form(sigma_noise, atol):
    # The smallest allowed noise, with one elite tested 4 times, is still accurate to atol.
    x, p, _ = random_map(2, 30)
    best = int(np.argmax(p))
    p[best] = 20.0  # far above the rest (<= 10): its observations keep it the argmax
    mboa = MBOA(x, p, alpha=None, performance_scale=1.0, sigma_noise=sigma_noise)
    ys = [19.0, 22.0, 18.0, 19.5]
    for y in ys:
        assert mboa.suggest().index == best
        mboa.observe(y)
    mu_ref, var_ref = closed_form(x, p, [best] * 4, ys, rho=0.3, sigma_noise=sigma_noise)
    mu, sd = mboa.posterior()
    np.testing.assert_allclose(mu.numpy(), mu_ref, atol=atol)
    np.testing.assert_allclose(sd.numpy() ** 2, np.clip(var_ref, 0, None), atol=atol)
    assert mu[best].item() == pytest.approx(np.mean(ys), abs=1e-3)  # mean of the repeats


def test_posterior_never_builds_the_candidate_by_candidate_kernel(monkeypatch):
    x, p, _ = random_map(3, 300)
    calls: list[tuple[int, int, bool]] = []
    original = gpytorch.kernels.MaternKernel.forward

    def spy(self, x1, x2, diag=False, **kw):
        calls.append((x1.shape[-2], x2.shape[-2], bool(diag)))
        return original(self, x1, x2, diag=diag, **kw)

    monkeypatch.setattr(gpytorch.kernels.MaternKernel, "forward", spy)
    mboa = MBOA(x, p, alpha=None)
    for _ in range(5):
        mboa.observe(float(p[mboa.suggest().index]) * 0.5)
    assert calls and all(diag or min(n1, n2) <= 1 for n1, n2, diag in calls)  # M-BOA's own
    calls.clear()
    exact = exact_gp_of(mboa)
    exact.predict_marginals()  # the oracle's diagonal-only prediction
    assert calls and all(diag or min(n1, n2) <= 5 for n1, n2, diag in calls)
    calls.clear()
    with torch.no_grad():  # the spy does see GPyTorch's default full covariance
        _ = exact(exact.inputs).variance
    assert any(not diag and min(n1, n2) >= 300 for n1, n2, diag in calls)


# --------------------------------------------------------------------------- acquisition
def test_first_suggestion_is_the_best_elite_and_ties_go_to_lowest_row():
    for seed in range(5):
        x, p, _ = random_map(10 + seed, 200)
        mboa = MBOA(x, p)
        s = mboa.suggest()
        assert s.index == int(np.argmax(p)) and s.trial == 1
        assert s.mean == pytest.approx(p.max())
        assert s.std == pytest.approx(mboa.performance_scale)  # unit prior variance
    x, p, _ = random_map(20, 50)
    p[[7, 3, 31]] = p.max() + 1.0
    assert MBOA(x, p).suggest().index == 3


def test_suggestion_maximises_ucb_over_the_map():
    x, p, rng = random_map(4, 120)
    mboa = MBOA(x, p, kappa=0.5, alpha=None)
    for _ in range(6):
        s = mboa.suggest()
        mu, sd = mboa.posterior()
        ucb = mu + 0.5 * sd
        assert s.index == int(torch.argmax(ucb))
        assert s.acquisition == pytest.approx(float(ucb.max()), rel=1e-12)
        mboa.observe(float(rng.uniform(0, 10)))


def test_tested_elite_is_retried_only_if_allowed():
    x = np.array([[0.0, 0.0], [0.25, 0.0]])
    p = np.array([1.0, 0.2])
    for allow, expected in ((True, 0), (False, 1)):
        mboa = MBOA(x, p, alpha=None, allow_repeats=allow)
        assert mboa.suggest().index == 0
        mboa.observe(1.0)
        assert mboa.suggest().index == expected
    mboa = MBOA(x, p, alpha=None, allow_repeats=False)
    mboa.observe(float(p[mboa.suggest().index]))
    mboa.observe(float(p[mboa.suggest().index]))
    assert mboa.done and mboa.stop_reason == "exhausted"


def test_with_the_alpha_rule_a_tested_elite_is_never_retried():
    # Retrying elite j means UCB_j >= mu_x for all x, so max mu <= y_j + kappa * ~sigma_noise:
    # the alpha rule has already fired. allow_repeats only matters with alpha=None.
    for seed in range(20):
        x, prior, truth = damaged_world(seed)
        result = run_adaptation(MBOA(x, prior, allow_repeats=True), lambda i, t=truth: t[i])
        indices = [o.index for o in result.history]
        assert len(set(indices)) == len(indices)


def test_scale_invariance_of_the_normalised_gp():
    x, p, rng = random_map(5, 150)
    f = rng.uniform(0.1, 1.0, size=len(p)) * p
    runs = []
    for factor in (1.0, 7.0):
        mboa = MBOA(x, p * factor, alpha=None, max_trials=8)
        result = run_adaptation(mboa, lambda i, k=factor: f[i] * k)
        runs.append([o.index for o in result.history])
    assert runs[0] == runs[1]


# --------------------------------------------------------------------------- stopping rule
def test_stopping_rule_fires_exactly_at_alpha_times_max_mean():
    x = np.array([[0.0, 0.0], [0.3, 0.1], [0.5, 0.5]])
    p = np.array([10.0, 8.0, 6.0])
    alpha, rho, sn = 0.95, 0.3, 1e-3

    def gap(y):  # y - alpha * max_x mu_1(x) after observing y at elite 0
        mu, _ = closed_form(x, p, [0], [y], rho=rho, sigma_noise=sn)
        return y - alpha * mu.max()

    lo, hi = -50.0, 50.0  # gap is increasing in y: bisect its root
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if gap(mid) < 0 else (lo, mid)
    y_star = 0.5 * (lo + hi)
    assert 0 < y_star < 10  # the threshold is set by a neighbour's posterior mean
    for y, expect_done in ((y_star + 1e-7, True), (y_star - 1e-7, False)):
        mboa = MBOA(x, p, alpha=alpha, rho=rho, sigma_noise=sn, performance_scale=1.0)
        assert not mboa.done and mboa.suggest().index == 0
        obs = mboa.observe(y)
        assert mboa.done is expect_done
        assert mboa.stop_reason == ("alpha" if expect_done else None)
        mu_ref, _ = closed_form(x, p, [0], [y], rho=rho, sigma_noise=sn)
        assert obs.max_mean == pytest.approx(mu_ref.max(), rel=1e-9)


@pytest.mark.parametrize("alpha", [None, 0.95])
def test_stopping_rule_max_trials(alpha):
    x, p, _ = random_map(6, 80)
    mboa = MBOA(x, p, alpha=alpha, max_trials=4)
    for trial in range(1, 5):
        assert not mboa.done
        mboa.suggest()
        mboa.observe(0.0 if trial < 4 else -1.0)  # far below alpha * max mu
    assert mboa.done and mboa.stop_reason == "max_trials" and mboa.num_trials == 4
    with pytest.raises(MBOAStateError, match="done"):
        mboa.suggest()


# --------------------------------------------------------------------------- search quality
def damaged_world(seed: int):
    """A map on 70% of a 5^4 grid and a 'damaged' truth that penalises where the map is best.

    The map has a broad best region (peak 10) on the high side of one descriptor axis and a
    smaller region (peak 7) on the low side; the damage divides performance by ~7 on the
    high side, so the map's ranking walks through the broad region first.
    """
    rng = np.random.default_rng(seed)
    grid = np.array(list(itertools.product(range(5), repeat=4))) / 4.0
    x = grid[rng.random(len(grid)) < 0.7]
    axis = int(rng.integers(4))
    c0 = rng.uniform(0.2, 0.8, size=4)
    c0[axis] = rng.uniform(0.75, 1.0)
    c1 = rng.uniform(0.2, 0.8, size=4)
    c1[axis] = rng.uniform(0.0, 0.25)

    def bump(c, width):
        return np.exp(-((x - c) ** 2).sum(-1) / (2 * width**2))

    prior = 10 * bump(c0, 0.35) + 7 * bump(c1, 0.2) + rng.normal(0.0, 0.2, size=len(x))
    truth = prior * np.where(x[:, axis] > 0.5, 0.15, 1.0) + rng.normal(0.0, 0.2, size=len(x))
    return x, prior, truth


def test_mboa_beats_random_search_to_within_5_percent_of_the_best():
    mboa_trials, random_trials, ranking_trials = [], [], []
    for seed in range(12):
        x, prior, truth = damaged_world(seed)
        good = truth >= 0.95 * truth.max()
        mboa = MBOA(x, prior, alpha=None, max_trials=len(x), allow_repeats=False)
        n = 0
        while True:
            s = mboa.suggest()
            n += 1
            mboa.observe(float(truth[s.index]))
            if good[s.index]:
                break
        mboa_trials.append(n)
        # Expected draws without replacement until the first of G good elites among N.
        random_trials.append((len(x) + 1) / (good.sum() + 1))
        # No learning: trying the map's elites best first.
        ranking_trials.append(int(np.argmax(good[np.argsort(-prior, kind="stable")])) + 1)
    assert np.mean(mboa_trials) < 0.25 * np.mean(random_trials), (mboa_trials, random_trials)
    assert np.mean(mboa_trials) < 0.75 * np.mean(ranking_trials), (mboa_trials, ranking_trials)


def test_run_adaptation_agrees_with_ask_tell():
    x, prior, truth = damaged_world(3)
    cells = [tuple(row) for row in (x * 4).round().astype(int)]
    result = run_adaptation(MBOA(x, prior, ids=cells), lambda i: float(truth[i]))
    mboa = MBOA(x, prior, ids=cells)
    while not mboa.done:
        s = mboa.suggest()
        assert mboa.suggest() is s  # idempotent while pending
        mboa.observe(float(truth[s.index]))
    assert result.history == mboa.history
    assert result.best == mboa.best and result.num_trials == mboa.num_trials
    assert result.stop_reason == mboa.stop_reason
    assert result.best.performance == max(float(truth[o.index]) for o in result.history)
    assert result.best.id == cells[result.best.index]
    assert result.best_so_far == sorted(result.best_so_far)
    assert 0 < result.mboa_time_s <= result.wall_time_s


def test_full_hexapod_sized_map_runs():
    grid = np.array(list(itertools.product(range(5), repeat=6))) / 4.0
    rng = np.random.default_rng(0)
    prior = rng.uniform(0, 25, size=len(grid))
    mboa = MBOA(grid, prior)
    for _ in range(3):
        mboa.observe(float(prior[mboa.suggest().index]) * 0.3)
    mu, sd = mboa.posterior()
    assert mu.shape == sd.shape == (15_625,)


# --------------------------------------------------------------------------- error paths
def test_protocol_errors():
    x, p, _ = random_map(7, 30)
    mboa = MBOA(x, p)
    with pytest.raises(MBOAStateError, match="suggest\\(\\) was not called"):
        mboa.observe(1.0)
    mboa.suggest()
    for bad in (math.nan, math.inf, -math.inf, "1.0", None, True, torch.ones(2), [1.0]):
        with pytest.raises(ValueError, match="finite real number"):
            mboa.observe(bad)
    assert mboa.pending is not None and mboa.num_trials == 0  # bad values change nothing
    mboa.observe(np.float32(1.0))  # numpy and 1-element tensors are fine
    mboa.suggest()
    mboa.observe(torch.tensor([2.0]))
    assert [o.performance for o in mboa.history] == [1.0, 2.0]
    with pytest.raises(MBOAStateError, match="already observed"):
        mboa.observe(1.0)


@pytest.mark.parametrize(
    ("option", "value", "error", "match"),
    [
        ("kappa", -0.1, ValueError, r"kappa=-0.1 is out of range: allowed \[0, inf\)"),
        ("kappa", math.nan, ValueError, "kappa=nan"),
        ("alpha", 0.0, ValueError, r"alpha=0.0 is out of range: allowed \(0, 1\]"),
        ("alpha", 1.5, ValueError, "alpha=1.5"),
        ("rho", 0.0, ValueError, r"rho=0.0 is out of range: allowed \(0, inf\)"),
        ("sigma_noise", 1e-7, ValueError, r"sigma_noise=1e-07 is out of range: allowed \[1e-06"),
        ("max_trials", 0, ValueError, "max_trials=0"),
        ("max_trials", 2.5, TypeError, "max_trials must be an int"),
        ("max_trials", True, TypeError, "max_trials must be an int"),
        ("performance_scale", -1.0, ValueError, "performance_scale=-1.0"),
        ("allow_repeats", 1, TypeError, "allow_repeats must be a bool"),
        ("rho", "0.3", TypeError, "rho must be a real number"),
        ("lengthscale", 0.3, TypeError, "unknown M-BOA option"),
    ],
)
def test_option_validation(option, value, error, match):
    x, p, _ = random_map(8, 10)
    with pytest.raises(error, match=match):
        MBOA(x, p, **{option: value})


def test_input_validation():
    x, p, _ = random_map(9, 10)
    with pytest.raises(ValueError, match="normalised to \\[0, 1\\]"):
        MBOA(x * 4, p)
    with pytest.raises(ValueError, match="shape \\(N, d\\)"):
        MBOA(x[:, 0], p)
    with pytest.raises(ValueError, match="10 descriptors but 9 prior"):
        MBOA(x, p[:9])
    with pytest.raises(ValueError, match="non-finite value at \\[4\\]"):
        MBOA(x, np.where(np.arange(10) == 4, np.nan, p))
    with pytest.raises(ValueError, match="duplicate rows"):
        MBOA(np.vstack([x, x[:1]]), np.append(p, 1.0))
    with pytest.raises(ValueError, match="10 descriptors but 3 ids"):
        MBOA(x, p, ids=["a", "b", "c"])
    with pytest.raises(ValueError, match="unknown M-BOA preset 'fast'"):
        MBOA(x, p, config="fast")
    with pytest.raises(TypeError, match="config must be"):
        MBOA(x, p, config=0.3)


def test_presets():
    assert PRESETS["paper"] == MBOAConfig()
    assert (MBOAConfig().kappa, MBOAConfig().alpha, MBOAConfig().rho,
            MBOAConfig().sigma_noise) == (0.05, 0.95, 0.3, 0.001)
    ite = MBOAConfig.from_preset("ite")
    assert (ite.rho, ite.alpha, ite.max_trials, ite.kappa) == (0.4, 0.9, 20, 0.05)
    assert ite.sigma_noise**2 == pytest.approx(1e-3)  # the IT&E code's K diagonal term
    x, p, _ = random_map(11, 10)
    mboa = MBOA(x, p, config="ite", rho=0.2)
    assert mboa.config.rho == 0.2 and mboa.config.alpha == 0.9
    assert MBOA(x, p, config=ite, max_trials=5).config.max_trials == 5
    assert MBOAConfig.from_preset("paper", alpha=None).to_dict()["alpha"] is None


def test_performance_scale_of_an_all_zero_map_is_one():
    x, _, _ = random_map(12, 10)
    assert MBOA(x, np.zeros(10)).performance_scale == 1.0
