"""The two host-side algorithms of hmc_jax.robust against known answers and a second
implementation; no JAX.

CMA-ES (``robust.cmaes``; Hansen 2016, arXiv:1604.00772): a shifted quadratic
f(x) = Σ (x_i - c_i)² on [0, 1]^5 with c = (-0.3, 0.2, 0.5, 0.7, 1.4). Its minimiser
over the box is c clipped to the box, (0, 0.2, 0.5, 0.7, 1), on two faces, with minimum
0.3² + 0.4² = 0.25 (the problem separates by coordinate, and each 1-D parabola's
minimum over [0, 1] is at the clipped vertex).

Subset simulation (``robust.subset``; Au & Beck 2001, Prob. Eng. Mech. 16:263-277):
g(u) = β - Σ u_i / √d with u ~ N(0, I_d). Σ u_i / √d ~ N(0, 1), so
p_f = P(g < 0) = Φ(-β) exactly: 1.350e-3 at β = 3, 3.398e-6 at β = 4.5. Second
implementation: OpenTURNS ``SubsetSampling`` on the same problems.
"""
import math

import numpy as np
import pytest
from scipy.stats import norm

from hmc_jax.robust.cmaes import minimize
from hmc_jax.robust.subset import combine, subset_simulation

C = np.array([-0.3, 0.2, 0.5, 0.7, 1.4])
X_STAR = np.clip(C, 0.0, 1.0)
F_STAR = 0.25
D = 10


def quadratic(x, generation):
    return np.sum((x - C) ** 2, axis=1)


def linear(beta):
    return lambda u: beta - u.sum(axis=1) / math.sqrt(u.shape[1])


# --- CMA-ES --------------------------------------------------------------------------

def test_cmaes_finds_minimum_on_a_face_and_beats_random_sampling():
    r = minimize(quadratic, np.zeros(5), np.ones(5), budget=3000, popsize=10, seed=0)
    assert r.f.shape == (3000,) and r.x.shape == (3000, 5)
    assert r.stopped == "budget"
    assert abs(r.f[r.best] - F_STAR) < 1e-3
    np.testing.assert_allclose(r.x[r.best], X_STAR, atol=1e-2)
    # the budget is spent: cma's own criteria restart the search instead of ending it
    assert r.restarts == len(r.terminations) >= 1
    assert all(t for t in r.terminations)
    np.testing.assert_array_equal(np.bincount(r.generation), np.full(300, 10))
    u = np.random.default_rng(0).uniform(size=(3000, 5))
    assert r.f[r.best] < quadratic(u, 0).min()


def test_cmaes_points_stay_inside_the_box():
    lower, upper = np.array([-2.0, 0.1, 3.0]), np.array([-1.9, 0.3, 7.0])
    seen = []

    def objective(x, generation):
        seen.append(x)
        return np.sum((x - np.array([5.0, -5.0, 5.0])) ** 2, axis=1)  # corner outside

    r = minimize(objective, lower, upper, budget=400, popsize=8, seed=1)
    x = np.concatenate(seen)
    assert np.all(x >= lower) and np.all(x <= upper)
    np.testing.assert_array_equal(x, r.x)
    np.testing.assert_allclose(r.x[r.best], [-1.9, 0.1, 5.0], atol=1e-3)


def test_cmaes_is_reproducible_and_leaves_the_global_generator_alone():
    def noisy(x, generation):
        np.random.seed(1000 + generation)  # an objective that uses numpy's global RNG
        np.random.rand(3)
        return quadratic(x, generation)

    np.random.seed(7)
    before = np.random.get_state()[1].copy()
    a = minimize(quadratic, np.zeros(5), np.ones(5), budget=200, popsize=4, seed=3)
    assert np.array_equal(np.random.get_state()[1], before)
    b = minimize(noisy, np.zeros(5), np.ones(5), budget=200, popsize=4, seed=3)
    c = minimize(quadratic, np.zeros(5), np.ones(5), budget=200, popsize=4, seed=4)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.f, b.f)
    assert not np.array_equal(a.x, c.x)


def test_cmaes_writes_nothing_to_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    minimize(quadratic, np.zeros(5), np.ones(5), budget=300, popsize=6, seed=0)
    assert list(tmp_path.iterdir()) == []


def test_cmaes_stop_below_stops_after_the_first_generation_below():
    shifted = lambda x, generation: quadratic(x, generation) - 0.26  # min -0.01
    r = minimize(shifted, np.zeros(5), np.ones(5), budget=3000, popsize=10, seed=0,
                 stop_below=0.0)
    assert r.stopped == "target"
    assert r.f.size < 3000
    last = r.generation == r.generation.max()
    assert np.any(r.f[last] < 0) and not np.any(r.f[~last] < 0)


def test_cmaes_ranks_minus_inf_first_and_nan_last_but_stores_them_raw():
    def objective(x, generation):
        f = quadratic(x, generation)
        f[x[:, 0] < 0.05] = -np.inf  # the worst failures
        f[x[:, 1] > 0.9] = np.nan    # failed evaluations
        return f

    r = minimize(objective, np.zeros(5), np.ones(5), budget=400, popsize=8, seed=2)
    assert np.isneginf(r.f).any() and r.f[r.best] == -np.inf
    assert r.x[r.best, 0] < 0.05


@pytest.mark.parametrize("kwargs, field", [
    (dict(budget=9, popsize=10), "budget"),
    (dict(budget=100, popsize=1), "popsize"),
    (dict(budget=100, popsize=10, lower=[0.0, 1.0], upper=[1.0, 1.0]), "lower"),
    (dict(budget=100, popsize=10, lower=[0.0, -np.inf], upper=[1.0, 1.0]), "lower"),
    (dict(budget=100, popsize=10, lower=[], upper=[]), "lower"),
    (dict(budget=100, popsize=10, sigma0=0.0), "sigma0"),
    (dict(budget=100, popsize=10, x0=[2.0, 0.5]), "x0"),
])
def test_cmaes_refuses_bad_input(kwargs, field):
    box = dict(lower=[0.0, 0.0], upper=[1.0, 1.0])
    box.update(kwargs)
    with pytest.raises(ValueError, match=field) as err:
        minimize(lambda x, g: x.sum(1), box.pop("lower"), box.pop("upper"), seed=0,
                 **box)
    if field == "budget":
        assert "9" in str(err.value) and ">= 10" in str(err.value)


# --- subset simulation ----------------------------------------------------------------

@pytest.mark.parametrize("beta, levels", [(3.0, 4), (4.5, 6)])
def test_subset_linear_limit_state_matches_phi_minus_beta(beta, levels):
    r = subset_simulation(linear(beta), D, n_per_level=1000, p0=0.1, seed=0)
    truth = norm.cdf(-beta)
    assert r.converged and r.stopped == "threshold"
    assert r.evaluations < 10_000
    assert r.evaluations == r.z.shape[0] == sum(lv.evaluations for lv in r.levels)
    assert len(r.levels) <= levels
    assert 0.05 < r.cov < 1.0
    assert abs(r.probability - truth) < 3 * r.cov * r.probability
    assert r.interval[0] < r.probability < r.interval[1]
    assert r.levels[-1].threshold == 0.0
    np.testing.assert_allclose(r.probability, np.prod([lv.probability for lv in r.levels]))
    # the recorded g is g at the recorded z; chains' calls are at most Nc points
    np.testing.assert_array_equal(r.g, linear(beta)(r.z))
    assert np.bincount(r.batch)[1:].max() <= 100 and np.all(np.diff(r.batch) >= 0)
    assert np.all(r.chain[r.level == 0] == -1) and np.all(r.chain[r.level > 0] >= 0)


def test_subset_reported_cov_matches_the_spread_of_independent_runs():
    """20 runs at β = 3, N = 500: the empirical CoV of the estimates is within a factor
    2 of the mean reported CoV (the reported one ignores the correlation between levels
    and is expected on the low side)."""
    runs = [subset_simulation(linear(3.0), D, n_per_level=500, seed=100 + s)
            for s in range(20)]
    p = np.array([r.probability for r in runs])
    empirical = p.std(ddof=1) / p.mean()
    reported = np.mean([r.cov for r in runs])
    assert 0.5 < empirical / reported < 2.0
    mean, cov, _ = combine(runs)
    assert abs(mean - norm.cdf(-3.0)) < 3 * cov * mean


def test_subset_is_reproducible():
    a = subset_simulation(linear(3.0), D, n_per_level=200, seed=5)
    b = subset_simulation(linear(3.0), D, n_per_level=200, seed=5)
    np.testing.assert_array_equal(a.z, b.z)
    assert a.probability == b.probability


@pytest.mark.parametrize("beta", [3.0, 4.5])
def test_subset_agrees_with_openturns(beta):
    ot = pytest.importorskip("openturns")
    calls = []

    def sample(x):
        x = np.asarray(x)
        calls.append(len(x))
        return linear(beta)(x)[:, None]

    ot.RandomGenerator.SetSeed(1)
    event = ot.ThresholdEvent(
        ot.CompositeRandomVector(ot.PythonFunction(D, 1, func_sample=sample),
                                 ot.RandomVector(ot.Normal(D))), ot.Less(), 0.0)
    algo = ot.SubsetSampling(event)
    algo.setMaximumOuterSampling(1)
    algo.setBlockSize(1000)
    algo.setConditionalProbability(0.1)
    algo.run()
    result = algo.getResult()
    p_ot, cov_ot = result.getProbabilityEstimate(), result.getCoefficientOfVariation()
    ours = subset_simulation(linear(beta), D, n_per_level=1000, p0=0.1, seed=0)
    assert sum(calls) < 10_000
    sd = math.hypot(cov_ot * p_ot, ours.cov * ours.probability)
    assert abs(p_ot - ours.probability) < 3 * sd


def test_subset_minus_inf_plateau_terminates_with_the_right_probability():
    """g = -inf where u_0 > 2, else 3 - u_0 (d = 2). g < 0 exactly where u_0 > 2 (the
    region 3 - u_0 < 0 is u_0 > 3, inside it): p_f = Φ(-2) = 0.02275. Once more than p0
    of a level sits on the plateau, its p0-quantile is -inf and that level is the last."""
    g = lambda u: np.where(u[:, 0] > 2.0, -np.inf, 3.0 - u[:, 0])
    r = subset_simulation(g, 2, n_per_level=1000, seed=1)
    assert r.converged and np.isneginf(r.g).any()
    assert r.levels[-1].probability > 0.1  # more than p0 on the plateau: quantile -inf
    assert abs(r.probability - norm.cdf(-2.0)) < 3 * r.cov * r.probability


def test_subset_stops_on_a_plateau_it_cannot_get_below():
    """g = max(1, 3 - u_0): never fails, g = 1 on u_0 ≥ 2 (probability Φ(-2)). The
    thresholds reach 1 and stay there; the run stops with P(g ≤ 1) ≈ Φ(-2) ≥ p_f = 0."""
    r = subset_simulation(lambda u: np.maximum(1.0, 3.0 - u[:, 0]), 2, seed=2)
    assert r.stopped == "stalled" and not r.converged
    assert r.levels[-1].threshold == 1.0
    assert abs(r.probability - norm.cdf(-2.0)) < 3 * r.cov * r.probability


def test_subset_nan_is_not_a_failure():
    g = lambda u: np.where(u[:, 0] > 1.0, np.nan, 2.0 - u[:, 1])  # nan: u_0 > 1
    r = subset_simulation(g, 2, n_per_level=1000, seed=3)
    truth = norm.cdf(-2.0) * norm.cdf(1.0)
    assert abs(r.probability - truth) < 3 * r.cov * r.probability


def test_subset_budget_stops_before_a_level_that_would_exceed_it():
    r = subset_simulation(linear(4.5), D, n_per_level=1000, seed=0, budget=2500)
    assert r.stopped == "budget" and not r.converged
    assert 1800 < r.evaluations <= 1900 and len(r.levels) == 2
    assert r.probability > norm.cdf(-4.5)  # an estimate of P(g ≤ b_1), an upper bound
    with pytest.raises(ValueError, match="converged"):
        combine([r])


@pytest.mark.parametrize("kwargs, field", [
    (dict(n_per_level=1005), "n_per_level"),
    (dict(p0=0.3), "p0"),
    (dict(budget=10), "budget"),
    (dict(proposal_scale=0.0), "proposal_scale"),
])
def test_subset_refuses_bad_input(kwargs, field):
    with pytest.raises(ValueError, match=field):
        subset_simulation(linear(3.0), D, **kwargs)


def test_combine_of_k_equal_runs_divides_the_cov_by_sqrt_k():
    r = subset_simulation(linear(3.0), D, n_per_level=200, seed=0)
    for k in (1, 4, 9):
        mean, cov, (lo, hi) = combine([r] * k)
        assert mean == pytest.approx(r.probability)
        assert cov == pytest.approx(r.cov / math.sqrt(k))
        half = 1.959963984540054 * math.sqrt(math.log1p(cov ** 2))
        assert (lo, hi) == pytest.approx((mean * math.exp(-half), mean * math.exp(half)))


def test_subset_gets_below_a_plateau_covering_most_of_the_space():
    """g = min(0.15, 3 − u_0): 0.15 on 99.8 % of the space (as an aerodynamic study's
    margin, set by the first step's deflection, which no coefficient moves), below it
    only for u_0 > 2.85; p_f = P(u_0 > 3) = Φ(−3) = 1.35e-3 exactly. The plateau at the
    p0-quantile makes the next domain the strict {g < 0.15} (module docstring, "Ties")."""
    g = lambda u: np.minimum(0.15, 3.0 - u[:, 0])  # noqa: E731
    r = subset_simulation(g, 2, n_per_level=1000, p0=0.1, seed=4)
    assert r.converged and r.stopped == "threshold"
    assert r.levels[0].threshold == 0.15 and r.levels[0].probability < 0.1  # strict level
    truth = norm.cdf(-3.0)
    assert abs(r.probability - truth) < 3 * r.cov * r.probability
    assert r.evaluations < 10_000
