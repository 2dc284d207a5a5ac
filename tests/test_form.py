"""FORM by improved HL-RF and importance sampling at the design point
(``robust.form``) against exact answers, a second optimiser and OpenTURNS; no JAX.

Problems, all in standard normal space z ~ N(0, I_d), failure g(z) < 0:

- linear (Au & Beck 2001's test form, as benchmarks/rare_events.py):
  g = β − Σ z_i / √d, d = 10. Σ z_i / √d ~ N(0, 1): p_f = Φ(−β) exactly, the design
  point is β·(1, …, 1)/√d and FORM is exact;
- random linear g = b − a·z (Hypothesis): β = b/‖a‖, z* = b·a/‖a‖² exactly;
- the axial stressed beam, OpenTURNS' documented use case
  (``openturns.usecases.stressed_beam``): g = R − F/(π·10⁻⁴) with R ~ LogNormal(mean
  3·10⁶, sd 3·10⁵), F ~ Normal(750, 50). In standard space R = exp(μ_l + σ_l z_1),
  σ_l² = ln(1 + 0.1²), μ_l = ln(3·10⁶) − σ_l²/2, F = 750 + 50 z_2 (the marginal
  transforms Φ⁻¹∘F_i that OpenTURNS' isoprobabilistic transformation also uses); g is
  written in MPa (÷10⁶), the same event. Exact p_f by one quadrature over F:
  p_f = ∫ φ(z_2) Φ((ln(F(z_2)/(π·10⁻⁴)) − μ_l)/σ_l) dz_2;
- a convex parabola, d = 10: g = 3 − z_10 + κ/2 Σ_{i<10} z_i², κ = 0.1. The design
  point is (0, …, 0, 3) (κβ < 1), FORM's Φ(−3) = 1.35e-3 is far off, and the exact
  p_f = E[Φ(−3 − κX/2)], X ~ χ²_9, is one quadrature: 3.53e-4 (a Monte Carlo run of
  2·10⁷ draws gave 3.49e-4 ± 1.2 %; Breitung's asymptotic Φ(−β)(1 + βκ)^(−9/2) gives
  4.1e-4): importance sampling must find it, not Φ(−β);
- a quartic, D. Yang, "Chaos control for numerical instability of first order
  reliability method", Commun. Nonlinear Sci. Numer. Simul. 15 (2010) 3131-3141:
  g = x_1⁴ + 2 x_2⁴ − 20, x_i = 10 + 5 z_i, on which plain HL-RF from the origin
  cycles between two points (shown below) and the line search converges.
"""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate, optimize, stats

from hmc_jax.robust.form import hlrf, importance_sampling

D = 10


def linear(beta, d=D):
    """g = β − Σ z_i/√d with its exact gradient."""
    def g(z):
        return beta - z.sum(axis=1) / math.sqrt(d), np.full(z.shape, -1.0 / math.sqrt(d))
    return g


SIGMA_L = math.sqrt(math.log1p(0.1 ** 2))
MU_L = math.log(3e6) - SIGMA_L ** 2 / 2


def beam(z):
    """The axial stressed beam in standard space, in MPa (module docstring)."""
    r = np.exp(MU_L + SIGMA_L * z[:, 0])
    f = 750.0 + 50.0 * z[:, 1]
    grad = np.stack([SIGMA_L * r / 1e6, np.full(len(z), -50.0 / (100 * math.pi))], axis=1)
    return r / 1e6 - f / (100 * math.pi), grad


BEAM_SYMBOLIC = f"exp({MU_L!r}+{SIGMA_L!r}*z0)/1e6-(750+50*z1)/(100*pi_)"
KAPPA = 0.1


def parabola(z):
    v = 3.0 - z[:, -1] + KAPPA / 2 * np.sum(z[:, :-1] ** 2, axis=1)
    grad = np.concatenate([KAPPA * z[:, :-1], -np.ones((len(z), 1))], axis=1)
    return v, grad


PARABOLA_SYMBOLIC = "3-z9+%r*(%s)/2" % (KAPPA, "+".join(f"z{i}^2" for i in range(9)))


def quartic(z):
    x = 10.0 + 5.0 * z
    v = x[:, 0] ** 4 + 2 * x[:, 1] ** 4 - 20.0
    return v, np.stack([20 * x[:, 0] ** 3, 40 * x[:, 1] ** 3], axis=1)


def beam_exact():
    def integrand(z2):
        f = 750.0 + 50.0 * z2
        return stats.norm.pdf(z2) * stats.norm.cdf(
            (math.log(f / (math.pi * 1e-4)) - MU_L) / SIGMA_L)
    return integrate.quad(integrand, -14.0, 14.0, epsabs=0.0, epsrel=1e-11)[0]


def parabola_exact():
    return integrate.quad(lambda x: stats.norm.cdf(-3.0 - KAPPA * x / 2) * stats.chi2.pdf(x, 9),
                          0.0, np.inf, epsabs=0.0, epsrel=1e-11)[0]


# --- OpenTURNS, the second implementation ----------------------------------------------

def ot_event(ot, formula, d):
    """{f(Z) < 0} with Z ~ ot.Normal(d), f a SymbolicFunction of z0 … z{d-1}."""
    f = ot.SymbolicFunction([f"z{i}" for i in range(d)], [formula])
    return ot.ThresholdEvent(ot.CompositeRandomVector(f, ot.RandomVector(ot.Normal(d))),
                             ot.Less(), 0.0)


def ot_form(ot, event, d, solver):
    """ot.FORM from the origin with the solver's tolerances at 1e-10 (its defaults, 1e-5,
    leave the design point about 1e-4 off on the beam)."""
    solver.setStartingPoint([0.0] * d)
    for name in ("AbsoluteError", "RelativeError", "ResidualError", "ConstraintError"):
        getattr(solver, f"setMaximum{name}")(1e-10)
    solver.setMaximumIterationNumber(1000)
    algo = ot.FORM(solver, event)
    algo.run()
    return algo.getResult()


def ot_importance_sampling(ot, event, centre, target_cov, seed=1):
    """ot.ProbabilitySimulationAlgorithm on ImportanceSamplingExperiment(N(z*, I)),
    blocks of 100 until its CoV ≤ target_cov: (estimate, CoV, samples)."""
    ot.RandomGenerator.SetSeed(seed)
    d = len(centre)
    experiment = ot.ImportanceSamplingExperiment(
        ot.Normal(ot.Point(centre), ot.Point([1.0] * d), ot.CorrelationMatrix(d)))
    algo = ot.ProbabilitySimulationAlgorithm(event, experiment)
    algo.setBlockSize(100)
    algo.setMaximumOuterSampling(10_000)
    algo.setMaximumCoefficientOfVariation(target_cov)
    algo.run()
    r = algo.getResult()
    return (r.getProbabilityEstimate(), r.getCoefficientOfVariation(),
            r.getOuterSampling() * r.getBlockSize())


# --- linear limit states: exact answers ------------------------------------------------

@pytest.mark.parametrize("beta", [3.0, 4.5])
def test_linear_limit_state_is_exact(beta):
    """HL-RF's linearisation of a linear g is g itself: one step from the origin lands on
    the design point β·(1, …, 1)/√d (to rounding: 1e-6 is far above it), and FORM's
    Φ(−β) is the exact p_f. Importance sampling at that point is unbiased: within 3 of
    its own CoV of the exact Φ(−β) (a 3σ band of the estimator's normal limit)."""
    r = hlrf(linear(beta), D)
    assert r.converged and r.stopped == "converged"
    assert r.beta == pytest.approx(beta, abs=1e-6)
    np.testing.assert_allclose(r.design_point, beta / math.sqrt(D), atol=1e-6)
    np.testing.assert_allclose(r.alpha, 1 / math.sqrt(D), atol=1e-12)
    assert r.pf == pytest.approx(stats.norm.cdf(-beta), rel=1e-5)
    # the origin, then one line search of 4 lengths in one call; λ = 1 accepted
    assert (r.iterations, r.evaluations, r.calls, r.steps) == (1, 5, 2, (1.0,))
    assert len(r.history) == 2 and r.history[0][1] == pytest.approx(beta)

    s = importance_sampling(lambda z: linear(beta)(z)[0], r.design_point, seed=0)
    truth = stats.norm.cdf(-beta)
    assert s.converged and s.cov <= 0.3 and s.samples % 100 == 0
    assert abs(s.probability - truth) < 3 * s.cov * s.probability
    assert s.interval[0] < s.probability < s.interval[1]
    assert s.failures == int(np.sum(s.g < 0)) and s.z.shape == (s.samples, D)
    np.testing.assert_allclose(s.weights, np.exp(-s.z @ r.design_point + beta ** 2 / 2))


@settings(max_examples=60, deadline=None)
@given(a=st.lists(st.floats(-3, 3, allow_subnormal=False), min_size=1, max_size=8)
       .filter(lambda v: np.linalg.norm(v) >= 0.1),
       b=st.floats(-6, 6, allow_subnormal=False))
def test_random_linear_limit_states(a, b):
    """g = b − a·z: its design point is the foot of the perpendicular from the origin,
    b·a/‖a‖², and β = b/‖a‖ (negative when b < 0: the origin fails). Exact, to 1e-6."""
    a = np.array(a)
    r = hlrf(lambda z: (b - z @ a, np.tile(-a, (len(z), 1))), len(a))
    assert r.converged
    assert r.beta == pytest.approx(b / np.linalg.norm(a), abs=1e-6)
    np.testing.assert_allclose(r.design_point, b * a / (a @ a), atol=1e-6)


# --- nonlinear limit states against OpenTURNS ------------------------------------------

def test_beam_form_and_importance_sampling_agree_with_openturns_and_the_exact_pf():
    """The stressed beam (module docstring). FORM: ours (tol 1e-8) against ot.FORM with
    AbdoRackwitz and Cobyla at tolerances 1e-10, and against ot.FORM on the use case's own
    physical model and distribution (which checks that our standard-space g is
    OpenTURNS' isoprobabilistic transform of it). β agrees to 1e-7; the design point to
    1e-4 only: along the surface the distance to the origin is flat (second order), so a
    solver stopping on β or on g fixes the point to about the square root of its
    tolerance. FORM's p_f = Φ(−β) = 0.02998 is 3 % above the exact 0.02920 (the surface
    curves); importance sampling at z* (ours and OpenTURNS', CoV 0.05) agree with the exact
    p_f within 3 of their own CoV and with each other within 3 combined CoV."""
    ot = pytest.importorskip("openturns")
    from openturns.usecases import stressed_beam

    r = hlrf(beam, 2, tol=1e-8)
    assert r.converged and r.iterations <= 10
    assert r.evaluations == 1 + 4 * r.iterations
    event = ot_event(ot, BEAM_SYMBOLIC, 2)
    for solver in (ot.AbdoRackwitz(), ot.Cobyla()):
        res = ot_form(ot, event, 2, solver)
        assert not res.getIsStandardPointOriginInFailureSpace()
        assert r.beta == pytest.approx(res.getHasoferReliabilityIndex(), abs=1e-7)
        np.testing.assert_allclose(r.design_point, res.getStandardSpaceDesignPoint(),
                                   atol=1e-4)
        assert r.pf == pytest.approx(res.getEventProbability(), rel=1e-6)
    sm = stressed_beam.AxialStressedBeam()
    physical = ot.ThresholdEvent(ot.CompositeRandomVector(
        sm.model, ot.RandomVector(sm.distribution)), ot.Less(), 0.0)
    solver = ot.AbdoRackwitz()
    solver.setStartingPoint(sm.distribution.getMean())
    solver.setMaximumConstraintError(1e-3)  # in Pa: g is of order 10⁶
    algo = ot.FORM(solver, physical)
    algo.run()
    res = algo.getResult()
    assert r.beta == pytest.approx(res.getHasoferReliabilityIndex(), abs=1e-6)
    np.testing.assert_allclose(r.design_point, res.getStandardSpaceDesignPoint(), atol=1e-3)

    exact = beam_exact()
    assert exact == pytest.approx(0.02920, abs=1e-5) and r.pf > exact
    ours = importance_sampling(lambda z: beam(z)[0], r.design_point, target_cov=0.05,
                               max_samples=20_000, seed=0)
    p_ot, cov_ot, n_ot = ot_importance_sampling(ot, event, list(r.design_point), 0.05)
    assert ours.converged and cov_ot <= 0.05 and n_ot < 20_000
    assert abs(ours.probability - exact) < 3 * ours.cov * ours.probability
    assert abs(p_ot - exact) < 3 * cov_ot * p_ot
    assert abs(ours.probability - p_ot) < 3 * math.hypot(ours.cov * ours.probability,
                                                         cov_ot * p_ot)


def test_parabola_importance_sampling_finds_the_exact_pf_not_phi_minus_beta():
    """Convex parabola, d = 10 (module docstring): β = 3 and z* = (0, …, 0, 3), as
    ot.FORM finds (AbdoRackwitz, to 1e-8); FORM's Φ(−3) = 1.35e-3 is 3.8 × the exact
    3.53e-4. Importance sampling at z* to a CoV of 0.1 (ours and OpenTURNS') lands within
    3 of its own CoV of the exact p_f and 3 combined CoV of each other, and its interval
    excludes Φ(−β)."""
    ot = pytest.importorskip("openturns")
    z0 = np.full(D, 0.5)  # not the origin, whose HL-RF step lands on z* at once
    r = hlrf(parabola, D, z0=z0, tol=1e-8)
    assert r.converged and r.calls == 1 + r.iterations
    assert r.evaluations == 2 + 4 * r.iterations  # z0 and the origin, then the trials
    event = ot_event(ot, PARABOLA_SYMBOLIC, D)
    res = ot_form(ot, event, D, ot.AbdoRackwitz())
    assert r.beta == pytest.approx(res.getHasoferReliabilityIndex(), abs=1e-8)
    np.testing.assert_allclose(r.design_point, res.getStandardSpaceDesignPoint(), atol=1e-6)
    np.testing.assert_allclose(r.design_point, np.eye(D)[-1] * 3.0, atol=1e-6)

    exact = parabola_exact()
    assert 3.52e-4 < exact < 3.54e-4
    ours = importance_sampling(lambda z: parabola(z)[0], r.design_point, target_cov=0.1,
                               max_samples=20_000, seed=0)
    p_ot, cov_ot, _ = ot_importance_sampling(ot, event, list(r.design_point), 0.1)
    assert ours.converged
    assert abs(ours.probability - exact) < 3 * ours.cov * ours.probability
    assert abs(p_ot - exact) < 3 * cov_ot * p_ot
    assert abs(ours.probability - p_ot) < 3 * math.hypot(ours.cov * ours.probability,
                                                         cov_ot * p_ot)
    assert ours.interval[1] < r.pf


def test_quartic_plain_hlrf_cycles_and_the_line_search_converges():
    """Yang (2010)'s quartic (module docstring). Plain HL-RF (λ = 1 always) from the
    origin ends in a 2-cycle between points at distances 0.93 and 0.99 from the origin;
    the improved iteration converges to the design point that scipy's SLSQP (minimise
    ‖z‖² subject to g = 0, from 30 random starts, the best kept) and ot.FORM (Cobyla,
    tolerances 1e-10) find: β = 2.36545 to 1e-7, z* to 1e-5 (the flatness of ‖z‖ along
    the surface, as for the beam)."""
    z, norms = np.zeros(2), []
    for _ in range(60):
        v, grad = quartic(z[None])
        z = (grad[0] @ z - v[0]) / (grad[0] @ grad[0]) * grad[0]
        norms.append(np.linalg.norm(z))
    assert abs(norms[-1] - norms[-3]) < 1e-6 and abs(norms[-1] - norms[-2]) > 0.05

    r = hlrf(quartic, 2, tol=1e-8, max_iter=100)
    assert r.converged and min(r.steps) < 1.0  # the line search shortened some steps
    cons = {"type": "eq", "fun": lambda x: quartic(x[None])[0][0],
            "jac": lambda x: quartic(x[None])[1][0]}
    starts = np.random.default_rng(0).normal(size=(30, 2)) * 2
    runs = [optimize.minimize(lambda x: x @ x, x0, jac=lambda x: 2 * x, constraints=[cons],
                              method="SLSQP", tol=1e-12) for x0 in starts]
    best = min((o for o in runs if o.success), key=lambda o: o.fun)
    assert r.beta == pytest.approx(math.sqrt(best.fun), abs=1e-7)
    np.testing.assert_allclose(r.design_point, best.x, atol=1e-5)
    ot = pytest.importorskip("openturns")
    res = ot_form(ot, ot_event(ot, "(10+5*z0)^4+2*(10+5*z1)^4-20", 2), 2, ot.Cobyla())
    assert r.beta == pytest.approx(res.getHasoferReliabilityIndex(), abs=1e-7)
    np.testing.assert_allclose(r.design_point, res.getStandardSpaceDesignPoint(), atol=1e-5)


# --- stopping short, bad input ----------------------------------------------------------

def test_nan_everywhere_stops_with_nonfinite_and_no_exception():
    r = hlrf(lambda z: (np.full(len(z), np.nan), np.zeros(z.shape)), 3)
    assert (r.stopped, r.converged, r.iterations, r.evaluations) == ("nonfinite", False, 0, 1)
    np.testing.assert_array_equal(r.design_point, np.zeros(3))


def test_nan_beyond_a_radius_shortens_the_steps_then_stops_at_the_last_finite_point():
    """Linear β = 4, d = 2, but g is nan where ‖z‖ > 3 (a simulation that fails there):
    the full step (to ‖z‖ = 4) is refused, λ = ½ accepted (‖z‖ = 2), then λ = ½ again
    (‖z‖ = 3); from there every trial is beyond 3 (λ ≥ 2⁻¹¹ in 3 calls of 4), so the
    iteration stops, "nonfinite", at ‖z‖ = 3: 1 + 4 + 4 + 12 evaluations."""
    lin = linear(4.0, 2)

    def g(z):
        v, grad = lin(z)
        return np.where(np.linalg.norm(z, axis=1) > 3.0 + 1e-12, np.nan, v), grad

    r = hlrf(g, 2)
    assert (r.stopped, r.converged, r.steps) == ("nonfinite", False, (0.5, 0.5))
    assert r.evaluations == 21 and r.calls == 6
    assert np.linalg.norm(r.design_point) == pytest.approx(3.0)


def test_zero_gradient_and_max_iter_are_named():
    flat = hlrf(lambda z: (np.ones(len(z)), np.zeros(z.shape)), 2)
    assert flat.stopped == "zero_gradient" and not flat.converged
    assert np.all(np.isnan(flat.alpha))
    short = hlrf(quartic, 2, tol=1e-8, max_iter=3)
    assert (short.stopped, short.iterations, short.converged) == ("max_iter", 3, False)
    assert short.evaluations == 1 + 3 * 4


def test_origin_in_the_failure_domain_gives_a_negative_beta():
    """g = −1 − z_0 (d = 2, from z0 = (0.3, −0.2)): the origin fails; z* = (−1, 0),
    β = −1, and Φ(−β) = Φ(1) = 0.84 is the exact P(z_0 > −1) (g is linear)."""
    r = hlrf(lambda z: (-1.0 - z[:, 0], np.tile([-1.0, 0.0], (len(z), 1))), 2,
             z0=[0.3, -0.2])
    assert r.converged and r.beta == pytest.approx(-1.0, abs=1e-9)
    np.testing.assert_allclose(r.design_point, [-1.0, 0.0], atol=1e-9)
    assert r.pf == pytest.approx(stats.norm.cdf(1.0), rel=1e-9)


def test_importance_sampling_nan_is_not_a_failure_and_runs_are_reproducible():
    """g = 3 − z_0 (d = 1), nan where z_0 > 4: the failures counted are 3 < z_0 ≤ 4,
    probability Φ(−3) − Φ(−4) = 1.318e-3 (within 3 CoV)."""
    g = lambda z: np.where(z[:, 0] > 4.0, np.nan, 3.0 - z[:, 0])  # noqa: E731
    a = importance_sampling(g, [3.0], target_cov=0.1, seed=7)
    truth = stats.norm.cdf(-3.0) - stats.norm.cdf(-4.0)
    assert a.converged and np.isnan(a.g).any()
    assert abs(a.probability - truth) < 3 * a.cov * a.probability
    b = importance_sampling(g, [3.0], target_cov=0.1, seed=7)
    c = importance_sampling(g, [3.0], target_cov=0.1, seed=8)
    np.testing.assert_array_equal(a.z, b.z)
    assert a.probability == b.probability and not np.array_equal(a.z[:5], c.z[:5])


def two_sided(z):
    """g = 2.5 − |z_0| (d = 2): two failure regions, z_0 > 2.5 and z_0 < −2.5, each with
    its own design point (±2.5, 0); exact p_f = 2Φ(−2.5) = 0.012419."""
    return 2.5 - np.abs(z[:, 0])


def test_defensive_mixture_finds_the_failure_region_the_design_point_misses():
    """Two failure regions (``two_sided``): importance sampling at one design point
    reaches only its own half, a 50 % error with a CoV that looks fine (Hesterberg
    1995's motivation); the defensive mixture 0.2 N(0, I) + 0.8 N(z*, I) is unbiased:
    within 3 of its own CoV of 2Φ(−2.5), its weights at most 1/0.2, its nominal share
    0.2 ± 4σ. OpenTURNS' ImportanceSamplingExperiment on the same ot.Mixture (a second
    implementation of the estimator) agrees within 3 combined CoV. Both take a fixed
    20,000 draws: stopped by their CoV, they stop after a thousand, before the nominal
    component has met the other region (about 1.2 draws of 1000 do), with a CoV that
    looks fine (measured: OpenTURNS' 0.0060, CoV 0.064, from 1000)."""
    ot = pytest.importorskip("openturns")
    exact = 2 * stats.norm.cdf(-2.5)
    plain = importance_sampling(two_sided, [2.5, 0.0], n_per_batch=500, target_cov=0.05,
                                seed=1)
    assert plain.converged and plain.nominal.sum() == 0 and plain.defensive == 0.0
    assert abs(plain.probability - exact / 2) < 3 * plain.cov * plain.probability
    assert plain.interval[1] < exact  # wrong, and sure of it
    lam = 0.2
    mix = importance_sampling(two_sided, [2.5, 0.0], n_per_batch=1000, target_cov=1e-3,
                              max_samples=20_000, seed=2, defensive=lam)
    assert mix.samples == 20_000 and mix.defensive == lam and mix.cov < 0.15
    assert abs(mix.probability - exact) < 3 * mix.cov * mix.probability
    assert mix.weights.max() <= 1 / lam * (1 + 1e-12) and np.all(mix.weights > 0)
    share = mix.nominal.mean()
    assert abs(share - lam) < 4 * math.sqrt(lam * (1 - lam) / mix.samples)
    # the weight is φ(z)/q(z) of the mixture, computed here directly
    phi = lambda z: np.exp(-0.5 * np.sum(z ** 2, axis=1)) / (2 * np.pi)  # noqa: E731
    q = lam * phi(mix.z) + (1 - lam) * phi(mix.z - np.array([2.5, 0.0]))
    np.testing.assert_allclose(mix.weights, phi(mix.z) / q, rtol=1e-12)

    ot.RandomGenerator.SetSeed(3)
    model = ot.SymbolicFunction(["z0", "z1"], ["2.5 - abs(z0)"])
    std = ot.Normal(2)
    event = ot.ThresholdEvent(ot.CompositeRandomVector(model, ot.RandomVector(std)),
                              ot.Less(), 0.0)
    mixture = ot.Mixture([ot.Normal(2), ot.Normal(ot.Point([2.5, 0.0]), ot.Point([1.0, 1.0]),
                                                  ot.CorrelationMatrix(2))], [lam, 1 - lam])
    algo = ot.ProbabilitySimulationAlgorithm(event, ot.ImportanceSamplingExperiment(mixture))
    algo.setBlockSize(1000)
    algo.setMaximumOuterSampling(20)
    algo.setMaximumCoefficientOfVariation(0.0)  # all 20 blocks
    algo.run()
    r = algo.getResult()
    p_ot, cov_ot = r.getProbabilityEstimate(), r.getCoefficientOfVariation()
    assert abs(p_ot - exact) < 3 * cov_ot * p_ot
    assert abs(mix.probability - p_ot) < 3 * math.hypot(mix.cov * mix.probability,
                                                        cov_ot * p_ot)


def test_defensive_zero_is_the_plain_density_draw_for_draw():
    g = lambda z: 3.0 - z[:, 0]  # noqa: E731
    a = importance_sampling(g, [3.0, 0.0], target_cov=0.2, seed=4)
    b = importance_sampling(g, [3.0, 0.0], target_cov=0.2, seed=4, defensive=0.0)
    np.testing.assert_array_equal(a.z, b.z)
    np.testing.assert_array_equal(a.weights, b.weights)
    # far out on the design point's side the mixture's weight underflows to 0, no nan
    far = importance_sampling(lambda z: -np.ones(len(z)), [40.0], n_per_batch=200,
                              max_samples=200, seed=0, defensive=0.5)
    assert np.all(np.isfinite(far.weights)) and far.weights.min() == 0.0


def test_importance_sampling_without_a_failure_does_not_converge():
    """No failing sample: p̂ = 0, δ undefined, and the interval is one-sided, (0, upper):
    with λ = 0 the rule of three on the weights' Kish size (a finite number, never inf
    or the "n/a" of issue 30); with λ > 0 the bound (1 − 0.05^(1/n))/λ."""
    r = importance_sampling(lambda z: np.ones(len(z)), [1.0, 0.0], n_per_batch=50,
                            max_samples=120)
    assert (r.probability, r.cov, r.samples) == (0.0, math.inf, 120)
    assert not r.converged and r.failures == 0 and r.one_sided
    n_e = r.weights.sum() ** 2 / np.sum(r.weights ** 2)
    assert 1.0 <= n_e < 120 and r.bound_basis == "effective_sample_size"
    assert r.interval == (0.0, pytest.approx(1.0 - 0.05 ** (1.0 / n_e), rel=1e-12))
    d = importance_sampling(lambda z: np.ones(len(z)), [1.0, 0.0], n_per_batch=50,
                            max_samples=120, defensive=0.3)
    assert d.one_sided and d.bound_basis == "defensive"
    assert d.interval == (0.0, pytest.approx((1.0 - 0.05 ** (1.0 / 120)) / 0.3, rel=1e-12))
    # a failing sample: two-sided again
    f = importance_sampling(lambda z: 2.0 - z[:, 0], [2.0], n_per_batch=50, max_samples=100)
    assert f.failures > 0 and not f.one_sided and f.bound_basis == "lognormal"
    assert 0.0 < f.interval[0] < f.probability < f.interval[1]


def test_zero_failure_bound_against_clopper_pearson():
    """Crude Monte Carlo as importance sampling (every weight 1, n_e = n): the bound is
    the exact one-sided Clopper-Pearson bound for 0 events in n (scipy's beta quantile,
    Clopper & Pearson 1934), about 3/n (the rule of three); λ > 0 divides the sampling
    density's bound by λ (every weight ≤ 1/λ), capped at 1; weights whose Kish size is
    below one give no bound at all."""
    from scipy.stats import beta as beta_dist

    from hmc_jax.robust.form import zero_failure_bound
    for n in (10, 40, 300, 3000):
        up, basis = zero_failure_bound(np.ones(n), 0.0)
        assert basis == "effective_sample_size"
        assert up == pytest.approx(beta_dist.ppf(0.95, 1, n), rel=1e-10)
        assert up < 3.0 / n and (n < 300 or up == pytest.approx(3.0 / n, rel=0.01))
        upd, basis = zero_failure_bound(np.ones(n), 0.25)
        assert basis == "defensive"
        assert upd == pytest.approx(min(1.0, beta_dist.ppf(0.95, 1, n) / 0.25), rel=1e-10)
    assert zero_failure_bound(np.ones(3), 0.5)[0] == 1.0  # capped
    # one weight carries everything: n_e = 1 → the bound of one sample, 0.95
    assert zero_failure_bound(np.array([1.0, 1e-12, 1e-12]), 0.0)[0] == pytest.approx(
        0.95, rel=1e-9)
    assert zero_failure_bound(np.zeros(5), 0.0) == (1.0, "none")


@pytest.mark.parametrize("kwargs, field", [
    (dict(d=0), "d"),
    (dict(tol=0.0), "tol"),
    (dict(tol=1.5), "tol"),
    (dict(max_iter=0), "max_iter"),
    (dict(steps=0), "steps"),
    (dict(line_search_calls=0), "line_search_calls"),
    (dict(z0=[0.0, 1.0]), "z0"),
    (dict(z0=[0.0, np.nan, 1.0]), "z0"),
])
def test_hlrf_refuses_bad_input(kwargs, field):
    args = dict(d=3)
    args.update(kwargs)
    with pytest.raises(ValueError, match=field):
        hlrf(linear(3.0, 3), args.pop("d"), **args)


def test_hlrf_refuses_a_g_of_the_wrong_shape():
    with pytest.raises(ValueError, match="g returned"):
        hlrf(lambda z: (np.zeros(len(z)), np.zeros((len(z), 2))), 3)


@pytest.mark.parametrize("kwargs, field", [
    (dict(design_point=[]), "design_point"),
    (dict(design_point=[[1.0]]), "design_point"),
    (dict(design_point=[np.inf]), "design_point"),
    (dict(n_per_batch=1), "n_per_batch"),
    (dict(max_samples=50), "max_samples"),
    (dict(target_cov=0.0), "target_cov"),
    (dict(seed=-1), "seed"),
    (dict(defensive=1.0), "defensive"),
    (dict(defensive=-0.1), "defensive"),
    (dict(defensive=float("nan")), "defensive"),
])
def test_importance_sampling_refuses_bad_input(kwargs, field):
    args = dict(design_point=[3.0])
    args.update(kwargs)
    with pytest.raises(ValueError, match=field):
        importance_sampling(lambda z: 3.0 - z[:, 0], args.pop("design_point"), **args)
    with pytest.raises(ValueError, match="g_values returned"):
        importance_sampling(lambda z: np.zeros((len(z), 1)), [3.0])
