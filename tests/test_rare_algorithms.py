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

Runs in lockstep (``robust.lockstep``): against the runs one after another (the rule of
``hmc-jax rare`` before it, written out here), bitwise, on g(u) = 1 for u_0 ≤ 1.6,
2.6 - u_0 beyond (a plateau over 94.5 % of the space; p_f = Φ(-2.6) = 4.66e-3 exactly).
"""
import math

import numpy as np
import pytest
from scipy.stats import norm

from hmc_jax.robust.cmaes import minimize
from hmc_jax.robust.lockstep import run_pooled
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


# --- several runs in lockstep (robust.lockstep) ----------------------------------------

def plateau(u):
    """1.0 on u_0 ≤ 1.6 (94.5 % of the space: more than N - p0·N samples of level 0 tie
    there), 2.6 - u_0 < 1 beyond: g < 0 exactly where u_0 > 2.6, p_f = Φ(-2.6)."""
    return np.where(u[:, 0] > 1.6, 2.6 - u[:, 0], 1.0)


def one_after_another(g, d, *, n, seed, max_levels, budget, target_cov, batch):
    """The runs of ``hmc-jax rare`` before lockstep (one run at a time, each given the
    budget left; stop at the target, at a run stopped short, or with less than N left),
    and the engine batches their calls took (a call of k points: ⌈k / batch⌉)."""
    runs, count, batches = [], 0, 0
    while budget - count >= n:
        r = subset_simulation(g, d, n_per_level=n, seed=seed + len(runs),
                              max_levels=max_levels, budget=budget - count)
        runs.append(r)
        count += r.evaluations
        batches += sum(-(-k // batch) for k in np.bincount(r.batch))
        done = [x for x in runs if x.converged]
        if (done and combine(done)[1] <= target_cov) or not r.converged:
            break
    return runs, batches


def _pooled(g, d, **kw):
    calls = []

    def evaluate(z, run, level, chain):
        calls.append((z.copy(), run, level, chain))
        return g(z)

    return run_pooled(evaluate, d, **kw), calls


@pytest.mark.parametrize("target_cov, budget, max_levels", [
    (0.15, 100_000, 20),   # 15 runs: every batch full
    (0.1, 3_000, 20),      # the budget decides: runs wait on it
    (0.1, 100_000, 2),     # the first run stops short: the one started beside it is not needed
    (0.05, 20_000, 20),    # the last run stops on the budget
])
def test_lockstep_runs_are_the_runs_one_after_another(target_cov, budget, max_levels):
    """Each run kept is bitwise the run alone with its seed and budget (samples, g,
    levels, chains, calls, thresholds, estimate); the runs kept are those of one run
    after another; every evaluation is logged with its run, level and chain; the engine
    takes at most as many batches, and the total stays within the budget."""
    kw = dict(n=200, seed=3, max_levels=max_levels, budget=budget, target_cov=target_cov)
    alone, batches_alone = one_after_another(plateau, 4, batch=20, **kw)
    pooled, calls = _pooled(plateau, 4, batch=20, n_per_level=kw.pop("n"), p0=0.1, **kw)
    assert len(pooled.runs) == len(alone)
    for a, b in zip(alone, pooled.runs):
        for f in ("z", "g", "level", "chain", "batch"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f), strict=True)
        assert (a.levels, a.probability, a.cov, a.stopped) == (
            b.levels, b.probability, b.cov, b.stopped)
    z = np.concatenate([c[0] for c in calls])
    for f, i in (("run", 1), ("level", 2), ("chain", 3)):
        np.testing.assert_array_equal(getattr(pooled, f), np.concatenate([c[i] for c in calls]))
    for k, r in enumerate(pooled.runs):
        mine = pooled.run == k
        np.testing.assert_array_equal(z[mine], r.z)
        np.testing.assert_array_equal(pooled.level[mine], r.level)
        np.testing.assert_array_equal(pooled.chain[mine], r.chain)
    assert np.bincount(pooled.run).tolist() == (
        [r.evaluations for r in pooled.runs] + list(pooled.cancelled))
    assert pooled.batches == len(calls) and max(len(c[0]) for c in calls) <= 20
    assert pooled.batches <= batches_alone
    assert len(z) <= budget


def test_lockstep_fills_the_plateau_level_batches():
    """Alone, every run's level 0 has fewer than p0·N samples below the plateau, so its
    level 1 runs m < 20 chains: batches of m padded to 20. In lockstep every batch holds
    20 points, and the 15 runs the CoV target 0.15 needs take 408 batches instead of 561;
    a rerun asks for the same batches (the resume of ``hmc-jax rare``)."""
    kw = dict(n_per_level=200, p0=0.1, seed=3, max_levels=20, budget=100_000,
              target_cov=0.15, batch=20)
    pooled, calls = _pooled(plateau, 4, **kw)
    alone, batches_alone = one_after_another(
        plateau, 4, n=200, seed=3, max_levels=20, budget=100_000, target_cov=0.15, batch=20)
    for r in alone:
        assert r.levels[0].threshold == 1.0 and r.levels[0].probability < 0.1  # plateau
        assert np.bincount(r.batch[r.level == 1]).max() < 20
    assert [len(c[0]) for c in calls] == [20] * pooled.batches
    assert (len(pooled.runs), pooled.batches, batches_alone) == (15, 408, 561)
    mean, cov, _ = combine(pooled.runs)
    assert cov <= 0.15 and abs(mean - norm.cdf(-2.6)) < 3 * cov * mean
    again, calls_again = _pooled(plateau, 4, **kw)
    assert len(calls_again) == len(calls) and all(
        np.array_equal(a[0], b[0]) for a, b in zip(calls, calls_again))
    np.testing.assert_array_equal(again.run, pooled.run)
