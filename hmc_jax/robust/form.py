"""The first-order reliability method (FORM) in standard normal space, by the improved
HL-RF iteration, and importance sampling at its design point.

References:
  A. M. Hasofer and N. C. Lind, "Exact and invariant second-moment code format",
    J. Eng. Mech. Div. ASCE 100 (1974) 111-121 (the reliability index as a distance);
  R. Rackwitz and B. Fiessler, "Structural reliability under combined random load
    sequences", Computers & Structures 9 (1978) 489-494 (the iteration, HL-RF);
  Y. Zhang and A. Der Kiureghian, "Two improved algorithms for reliability analysis",
    Proc. 6th IFIP WG 7.5 Conf. (Chapman & Hall, 1995) 297-304, and "Finite element
    reliability methods for inelastic structures", Report UCB/SEMM-97/05, UC Berkeley
    (the merit function and line search: improved HL-RF);
  A. Der Kiureghian, "First- and second-order reliability methods", ch. 14 of
    Engineering Design Reliability Handbook (CRC Press, 2005) (the whole of FORM);
  R. E. Melchers, "Importance sampling in structural systems", Structural Safety 6
    (1989) 3-10, and S. Engelund and R. Rackwitz, "A benchmark study on importance
    sampling techniques in structural reliability", Structural Safety 12 (1993)
    255-276 (sampling around the design point);
  T. Hesterberg, "Weighted average importance sampling and defensive mixture
    distributions", Technometrics 37 (1995) 185-194, and A. Owen and Y. Zhou, "Safe
    and effective importance sampling", J. Amer. Statist. Assoc. 95 (2000) 135-143
    (the defensive mixture).

Failure is F = {z : g(z) < 0}, z ~ N(0, I_d), as in :mod:`hmc_jax.robust.subset`.

Design point (Hasofer & Lind): z* = argmin ‖z‖ subject to g(z) = 0, the most likely
point of the limit state surface. At z*, z* is parallel to ∇g (the Lagrange condition):
z* = β·α with the unit importance vector α = −∇g(z*)/‖∇g(z*)‖, and the reliability index

    β = ‖z*‖ if g(0) > 0 (the origin is safe),  β = −‖z*‖ if g(0) < 0,

(g(0) = 0: β = 0). FORM replaces the surface by its tangent hyperplane at z*, whose
failure side holds probability exactly

    p_f ≈ Φ(−β)            (exact for a linear g).

HL-RF (Rackwitz & Fiessler): linearise g at z_k, g(z_k) + ∇g_k·(z − z_k) = 0; that
hyperplane's point nearest the origin is

    z_k + d_k = [(∇g_k·z_k − g_k) / ‖∇g_k‖²] ∇g_k,      d_k the HL-RF step.

Plain HL-RF takes z_{k+1} = z_k + d_k; on strongly curved surfaces it can cycle or
diverge. Improved HL-RF (Zhang & Der Kiureghian) takes z_{k+1} = z_k + λ_k d_k, λ_k by
an Armijo rule on the merit function

    m(z) = ½‖z‖² + c_k |g(z)|,      c_k > ‖z_k‖ / ‖∇g_k‖.

Why that c: ∇g_k·d_k = −g_k, so the one-sided derivative of m along d_k is

    m'(z_k; d_k) = z_k·d_k − c_k |g_k|
                 = −‖z_⊥‖² − (n·z_k) g_k / ‖∇g_k‖ − c_k |g_k|
                 ≤ −‖z_⊥‖² − |g_k| (c_k − ‖z_k‖/‖∇g_k‖),

(n = ∇g_k/‖∇g_k‖, z_⊥ = z_k − (n·z_k) n), negative unless z_k is already the design
point (g_k = 0 and z_k ∥ ∇g_k): d_k is a descent direction of m. Here
c_k = 2·max(‖z_k‖, ‖z_k + d_k‖) / ‖∇g_k‖: twice the bound, and at the origin (z_k = 0,
where the bound is 0 and m would only grow along d_k) twice |g_k|/‖∇g_k‖², the
distance to the linearised surface over ‖∇g_k‖; in units of z²/g, so the rule does not
depend on the units of g (FERUM's c = 2‖z‖/‖∇g‖ + 10 adds 10 in units of 1/g).

Line search, batched: the caller's g may be a simulation with its forward-mode
derivative, so each call is costly and a batch of points costs about one. The step
lengths λ = 1, ½, ¼, … (``steps`` of them, b = ½) are evaluated in ONE call of g, value
and gradient; λ_k is the first (largest) with

    m(z_k + λ d_k) ≤ m(z_k) + a λ m'(z_k; d_k),      a = ½,

(a = b = ½ as Der Kiureghian's chapter suggests). The gradient at the accepted point
comes with that call: one call per iteration. If none of the lengths is accepted, the
next ``steps`` lengths (b^steps, …) are tried in another call, at most
``line_search_calls`` calls per iteration (``stopped="line_search"`` after that). A
trial whose value or gradient is not finite is not accepted (the step shrinks away from
where the simulation fails); when no trial of the last call could be evaluated, the
iteration stops with ``"nonfinite"`` at the last iterate instead.

Convergence at z_k, checked before any further evaluation (both must hold):

    ‖d_k‖ ≤ tol · max(1, ‖z_k‖)      (the next full HL-RF step, ‖z_{k+1} − z_k‖ at
                                       λ = 1, is negligible: z_k ∥ ∇g_k and on the
                                       linearised surface),
    |g_k| ≤ tol · g_ref,              g_ref = max(|g(z_0)|, |g(0)|)

(g_ref: the start's value, as FERUM's |G/G0|, or the origin's when the start is on the
surface). A value or gradient at the iterate that is not finite (``"nonfinite"``), or a
zero gradient (``"zero_gradient"``: a plateau, no direction to follow), stops the
iteration with that reason and the last iterate: a failing simulation is data, not an
exception. g(0) is evaluated (in the first call, beside z_0) for the sign of β.

Importance sampling (Melchers; Engelund & Rackwitz): draw z ~ N(z*, I) (the standard
normal moved to the design point) and weight each draw by the likelihood ratio

    w(z) = φ_d(z) / φ_d(z − z*) = exp(−z·z* + ½‖z*‖²).

Then E[1{g(z) < 0} w(z)] = P(g < 0) under N(0, I) for any g: the estimate

    p̂ = (1/n) Σ 1{g_i < 0} w_i,      CoV δ = √(s² / n) / p̂,

(s²: the sample variance of 1{g < 0}·w) is unbiased whatever the curvature of the
surface, unlike Φ(−β). For a linear g half the draws fail and w is small on them, so δ
is small for few draws.

A design point is local: where the failure set has several regions (or HL-RF stopped
short), N(z*, I) may almost never reach the others, and p̂ is then unbiased in theory
but, for any n one can afford, far too low with a CoV that looks fine. The defensive
mixture (Hesterberg) draws from

    q(z) = λ φ_d(z) + (1 − λ) φ_d(z − z*),    0 ≤ λ < 1 (``defensive``),

each draw from the nominal density with probability λ, and weights it by

    w(z) = φ_d(z) / q(z) = 1 / (λ + (1 − λ) exp(z·z* − ½‖z*‖²)) ≤ 1/λ,

so the estimate stays unbiased and its variance is at most (p − λp²)/(λn): never worse
than crude Monte Carlo with λn draws, whatever the failure set, at the price of about
1/(1 − λ) more draws where z* was right. λ = 0 is the plain density above, draw for
draw. Draws come in batches of ``n_per_batch`` until δ ≤
``target_cov`` with at least one failure, or ``max_samples``. The 95 % interval is
lognormal, p̂·exp(±1.96 √ln(1 + δ²)) (``subset.lognormal_interval``): it stays positive
and has a longer upper side, as the distribution of an importance-sampling mean has
(a rare large weight pulls it up), and reads the same as subset simulation's.

With no failing sample p̂ = 0 and δ is undefined: there is no two-sided interval, only a
one-sided 95 % upper bound, and only where the samples carry information about the
nominal density (:func:`zero_failure_bound`). With λ > 0 every weight is ≤ 1/λ, so
p = E_q[w·1_F] ≤ P_q(F)/λ, and P_q(F) ≤ 1 − 0.05^(1/n) at 95 % (Clopper-Pearson with no
event in n): p ≤ (1 − 0.05^(1/n))/λ, a bound. With λ = 0 the weights are unbounded and
no bound follows from the samples alone; the rule of three on their Kish effective size
n_e = (Σw)²/Σw², 1 − 0.05^(1/n_e), is what they are worth as a sample of the nominal
density (crude Monte Carlo: w = 1, n_e = n, the exact bound), an estimate of a bound,
and none at all (1) when n_e < 1. Values of
g: −inf is a failure, nan is not (a failed evaluation is not evidence of failure), as in
:mod:`hmc_jax.robust.subset`; the raw values are kept in ``ISResult.g``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.special import ndtr

from hmc_jax.robust.subset import lognormal_interval

STOPPED = ("converged", "max_iter", "zero_gradient", "nonfinite", "line_search")
"""Why an HL-RF iteration ended: converged, or it stopped short."""

ARMIJO = 0.5
"""a: the fraction of the merit function's predicted decrease a step must achieve."""

SHRINK = 0.5
"""b: each trial step length is b times the previous one."""


@dataclass(frozen=True)
class FormResult:
    """FORM by improved HL-RF: the design point and what it cost.

    beta:         β, signed: −‖z*‖ when the origin fails (g(0) < 0)
    pf:           Φ(−β), the FORM probability
    design_point: (d,) z*, the last iterate (the best found when not converged)
    alpha:        (d,) −∇g/‖∇g‖ at z* (nan where the gradient there is zero or not
                  finite)
    iterations:   steps taken (accepted iterates after the start)
    evaluations:  points g was evaluated at (the origin, the start, every trial)
    calls:        calls of g
    converged:    both convergence criteria held
    stopped:      one of ``STOPPED``
    history:      one (z, g, ‖∇g‖) per iterate, the start first
    steps:        λ of each iteration
    """

    beta: float
    pf: float
    design_point: np.ndarray
    alpha: np.ndarray
    iterations: int
    evaluations: int
    calls: int
    converged: bool
    stopped: str
    history: tuple[tuple[np.ndarray, float, float], ...]
    steps: tuple[float, ...]


@dataclass(frozen=True)
class ISResult:
    """Importance sampling at a design point.

    probability: p̂ (0 when no draw failed)
    cov:         δ = √(s²/n)/p̂ (inf when no draw failed)
    interval:    95 % lognormal interval; when no draw failed, (0, upper) with the
                 one-sided 95 % upper bound of :func:`zero_failure_bound`
    one_sided:   no draw failed: ``interval`` is (0, a one-sided upper bound)
    bound_basis: how ``interval``'s upper end was found (``zero_failure_bound``)
    samples:     n, the draws evaluated
    failures:    draws with g < 0
    converged:   δ ≤ target_cov with at least one failure
    z:           (n, d) the draws, in evaluation order
    g:           (n,) g there, as returned
    weights:     (n,) w = φ(z)/q(z) (module docstring; φ(z)/φ(z − z*) for λ = 0)
    nominal:     (n,) bool, drawn from the nominal component φ (all False for λ = 0)
    defensive:   λ
    """

    probability: float
    cov: float
    interval: tuple[float, float]
    samples: int
    failures: int
    converged: bool
    z: np.ndarray
    g: np.ndarray
    weights: np.ndarray
    nominal: np.ndarray
    defensive: float
    one_sided: bool = False
    bound_basis: str = "lognormal"


#: :attr:`ISResult.bound_basis` of a zero-failure bound: rigorous with λ > 0, an estimate
#: from the effective sample size with λ = 0, none when that size is below one
BOUND_BASES = ("lognormal", "defensive", "effective_sample_size", "none")


def zero_failure_bound(weights, defensive: float, confidence: float = 0.95):
    """``(upper, basis)``: a one-sided upper bound of p at ``confidence`` when none of
    the n importance samples failed (module docstring).

    λ > 0: ``min(1, (1 − (1 − c)^(1/n))/λ)``, basis ``"defensive"`` (every weight ≤ 1/λ:
    a bound). λ = 0: ``1 − (1 − c)^(1/n_e)`` with the Kish size n_e = (Σw)²/Σw² of the
    weights, basis ``"effective_sample_size"`` (an estimate: the weights are unbounded);
    when n_e < 1 (or no weight is positive) the samples say nothing of the nominal
    density: 1, basis ``"none"``."""
    w = np.asarray(weights, dtype=float)
    alpha = 1.0 - confidence
    if defensive > 0.0:
        return min(1.0, -math.expm1(math.log(alpha) / w.size) / defensive), "defensive"
    s1, s2 = float(np.sum(w)), float(np.sum(w ** 2))
    n_e = s1 ** 2 / s2 if s2 > 0 and math.isfinite(s1) and math.isfinite(s2) else 0.0
    if n_e < 1.0:
        return 1.0, "none"
    return -math.expm1(math.log(alpha) / n_e), "effective_sample_size"


def hlrf(g: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], d: int, *,
         z0=None, tol: float = 1e-3, max_iter: int = 30, steps: int = 4,
         line_search_calls: int = 3) -> FormResult:
    """The design point of g by improved HL-RF (module docstring), from z0.

    g:                 ``g(Z) -> (values, gradients)``, Z of shape (m, d), values (m,),
                       gradients (m, d) (∂g/∂z at each point)
    d:                 dimension, >= 1
    z0:                (d,) finite start; None: the origin
    tol:               convergence tolerance, in (0, 1)
    max_iter:          at most this many iterations, >= 1
    steps:             trial step lengths 1, ½, …, ½^(steps−1) per call of g, >= 1
    line_search_calls: at most this many calls per iteration, >= 1
    """
    d = _integer("d", d, 1)
    max_iter = _integer("max_iter", max_iter, 1)
    steps = _integer("steps", steps, 1)
    line_search_calls = _integer("line_search_calls", line_search_calls, 1)
    if not (_number(tol) and 0.0 < tol < 1.0):
        raise ValueError(f"tol = {tol!r}: must be a number in (0, 1)")
    start = np.zeros(d) if z0 is None else np.array(z0, dtype=float)
    if start.shape != (d,) or not np.all(np.isfinite(start)):
        raise ValueError(f"z0 = {z0!r}: must be None or {d} finite numbers (shape ({d},))")

    counter = {"points": 0, "calls": 0}

    def call(z):
        z = np.atleast_2d(z)
        values, grads = g(z.copy())
        values = np.asarray(values, dtype=float)
        grads = np.asarray(grads, dtype=float)
        if values.shape != (len(z),) or grads.shape != (len(z), d):
            raise ValueError(f"g returned values of shape {values.shape} and gradients of "
                             f"shape {grads.shape} for {len(z)} points: must be "
                             f"({len(z)},) and ({len(z)}, {d})")
        counter["points"] += len(z)
        counter["calls"] += 1
        return values, grads

    # the origin (for the sign of β) and the start, in one call
    at_origin = not np.any(start)
    values, grads = call(start[None] if at_origin else np.stack([start, np.zeros(d)]))
    g0 = values[-1]
    z, gz, grad = start, values[0], grads[0]
    history = [(z.copy(), float(gz), float(np.linalg.norm(grad)))]
    taken: list[float] = []
    g_ref = max(abs(gz), abs(g0))
    stopped = "max_iter"
    if not (math.isfinite(g0) and math.isfinite(gz)):
        stopped = "nonfinite"
    while stopped == "max_iter":
        if not np.all(np.isfinite(grad)):
            stopped = "nonfinite"
            break
        norm = float(np.linalg.norm(grad))
        if norm == 0.0:
            stopped = "zero_gradient"
            break
        step = (grad @ z - gz) / norm ** 2 * grad - z
        if (np.linalg.norm(step) <= tol * max(1.0, np.linalg.norm(z))
                and abs(gz) <= tol * g_ref):
            stopped = "converged"
            break
        if len(taken) == max_iter:
            break
        target = np.linalg.norm(z + step)
        c = 2.0 * max(np.linalg.norm(z), target) / norm
        merit = 0.5 * z @ z + c * abs(gz)
        slope = z @ step - c * abs(gz)   # m'(z; d) < 0 (module docstring)
        accepted = None
        for k in range(line_search_calls):
            lam = SHRINK ** np.arange(k * steps, (k + 1) * steps)
            trial = z + lam[:, None] * step
            tv, tg = call(trial)
            ok = np.isfinite(tv) & np.all(np.isfinite(tg), axis=1)
            with np.errstate(invalid="ignore", over="ignore"):
                m = 0.5 * np.sum(trial ** 2, axis=1) + c * np.abs(tv)
                good = ok & (m <= merit + ARMIJO * lam * slope)
            if good.any():
                i = int(np.argmax(good))
                accepted = (trial[i], tv[i], tg[i], float(lam[i]))
                break
        if accepted is None:
            # the last call's trials all failed to evaluate: the simulation, not the
            # merit function, stopped the iteration
            stopped = "line_search" if ok.any() else "nonfinite"
            break
        z, gz, grad, lam_k = accepted
        taken.append(lam_k)
        history.append((z.copy(), float(gz), float(np.linalg.norm(grad))))

    norm = float(np.linalg.norm(grad)) if np.all(np.isfinite(grad)) else math.nan
    alpha = -grad / norm if norm > 0 else np.full(d, math.nan)
    radius = float(np.linalg.norm(z))
    beta = -radius if g0 < 0 else radius
    return FormResult(beta=beta, pf=float(ndtr(-beta)), design_point=z.copy(), alpha=alpha,
                      iterations=len(taken), evaluations=counter["points"],
                      calls=counter["calls"], converged=stopped == "converged",
                      stopped=stopped, history=tuple(history), steps=tuple(taken))


def importance_sampling(g_values: Callable[[np.ndarray], np.ndarray], design_point, *,
                        n_per_batch: int = 100, target_cov: float = 0.3,
                        max_samples: int = 100_000, seed: int = 0,
                        defensive: float = 0.0) -> ISResult:
    """Estimate P(g(z) < 0), z ~ N(0, I), by sampling N(design_point, I), or the
    defensive mixture λ N(0, I) + (1 − λ) N(design_point, I) (module docstring).

    g_values:     ``g_values(Z) -> values``, Z of shape (m, d), values (m,)
    design_point: (d,) finite, the centre of the sampling density (``FormResult.
                  design_point``)
    n_per_batch:  draws per call of g_values, >= 2
    target_cov:   stop once δ ≤ target_cov (with a failure), > 0
    max_samples:  at most this many draws, >= n_per_batch (the last batch is cut to fit)
    seed:         non-negative int; the same seed gives the same draws bit for bit
    defensive:    λ in [0, 1), the nominal density's share of the sampling density
                  (0: none, the draws and weights of the plain density exactly)
    """
    centre = np.array(design_point, dtype=float)
    if centre.ndim != 1 or centre.size < 1 or not np.all(np.isfinite(centre)):
        raise ValueError(f"design_point = {design_point!r}: must be a 1-d array of "
                         "finite numbers, at least one")
    n_per_batch = _integer("n_per_batch", n_per_batch, 2)
    max_samples = _integer("max_samples", max_samples, n_per_batch,
                           " (at least one batch of n_per_batch)")
    if not (_number(target_cov) and target_cov > 0 and math.isfinite(target_cov)):
        raise ValueError(f"target_cov = {target_cov!r}: must be a finite number > 0")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed = {seed!r}: must be a non-negative integer")
    if not (_number(defensive) and 0.0 <= defensive < 1.0):
        raise ValueError(f"defensive = {defensive!r}: must be a number in [0, 1), the "
                         "nominal density's share of the sampling mixture")
    lam = float(defensive)

    rng = np.random.Generator(np.random.PCG64(seed))
    d = centre.size
    half = 0.5 * centre @ centre
    zs, gs, ws, nom = [], [], [], []
    n, p, cov = 0, 0.0, math.inf
    while n < max_samples:
        m = min(n_per_batch, max_samples - n)
        if lam > 0.0:  # the component first, then the draw (λ = 0 draws no uniforms)
            from_nominal = rng.random(m) < lam
            z = np.where(from_nominal[:, None], 0.0, centre) + rng.standard_normal((m, d))
        else:
            from_nominal = np.zeros(m, bool)
            z = centre + rng.standard_normal((m, d))
        raw = np.asarray(g_values(z.copy()), dtype=float)
        if raw.shape != (m,):
            raise ValueError(f"g_values returned shape {raw.shape} for {m} points: must be "
                             f"({m},), one value per point")
        zs.append(z)
        gs.append(raw)
        if lam > 0.0:
            # 1/(λ + (1−λ)e^t), t = z·z* − ½‖z*‖², written e^−t/(λe^−t + 1 − λ) for
            # t > 0: no exponential of either branch overflows (both are evaluated)
            t = z @ centre - half
            e = np.exp(-np.abs(t))  # e^−t for t > 0, e^t for t ≤ 0
            ws.append(np.where(t > 0, e / (lam * e + (1 - lam)), 1.0 / (lam + (1 - lam) * e)))
        else:
            ws.append(np.exp(-z @ centre + half))
        nom.append(from_nominal)
        n += m
        h = np.where(np.concatenate(gs) < 0.0, np.concatenate(ws), 0.0)  # nan < 0: False
        p = float(h.mean())
        cov = math.sqrt(h.var(ddof=1) / n) / p if p > 0 else math.inf
        if p > 0 and cov <= target_cov:
            break
    g_all = np.concatenate(gs)
    w_all = np.concatenate(ws)
    failures = int(np.sum(g_all < 0.0))
    if p > 0:
        interval, basis = lognormal_interval(p, cov), "lognormal"
    elif failures == 0:  # no failing sample: a one-sided bound, or none
        upper, basis = zero_failure_bound(w_all, lam)
        interval = (0.0, upper)
    else:  # failing samples whose weights all underflowed to 0: nothing to bound by
        interval, basis = (0.0, 1.0), "none"
    return ISResult(probability=p, cov=cov, interval=interval, samples=n,
                    failures=failures, converged=p > 0 and cov <= target_cov,
                    z=np.concatenate(zs), g=g_all, weights=w_all,
                    nominal=np.concatenate(nom), defensive=lam, one_sided=p == 0,
                    bound_basis=basis)


def _number(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool)


def _integer(name, value, minimum, why=""):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} = {value!r}: must be an integer >= {minimum}{why}")
    return int(value)
