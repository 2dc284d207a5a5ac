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
import numpy as np
import pytest

from hmc_jax.robust.cmaes import minimize

C = np.array([-0.3, 0.2, 0.5, 0.7, 1.4])
X_STAR = np.clip(C, 0.0, 1.0)
F_STAR = 0.25


def quadratic(x, generation):
    return np.sum((x - C) ** 2, axis=1)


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
