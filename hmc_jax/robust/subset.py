"""Subset simulation (Au & Beck 2001) in standard normal space, one batch per
Markov-chain step.

Reference: S.-K. Au and J. L. Beck, "Estimation of small failure probabilities in high
dimensions by subset simulation", Probabilistic Engineering Mechanics 16 (2001)
263-277. Section numbers below are theirs; the formulas are written out in full.

Failure is F = {z : g(z) < 0}, z ~ N(0, I_d). A draw with margin exactly 0 passes.
Subset simulation writes the rare probability as a product of frequent ones,

    p_f = P(g ≤ b_0) · P(g ≤ b_1 | g ≤ b_0) ··· P(g < 0 | g ≤ b_{m-1}),
    b_0 > b_1 > ... > b_{m-1} > 0,

with each threshold b_j the p0-quantile of g over the N samples of level j, so that
each factor is about p0. Level 0 is plain Monte Carlo. The Nc = p0·N samples of level j
with the lowest g (all of them in {g ≤ b_j}) seed Nc Markov chains whose stationary
distribution is N(0, I) restricted to {g ≤ b_j}; each chain runs 1/p0 states including
its seed, which gives the N samples of level j + 1 for N - Nc new evaluations. The last
level m is the first whose p0-quantile is ≤ 0; its factor is the fraction of its
samples with g < 0 (strict).

Markov chains (§3, the modified Metropolis algorithm): from state z, each component i
proposes ξ_i = z_i + s·u_i with u_i ~ U(-1, 1) (a uniform proposal of half-width
s = ``proposal_scale``, symmetric, as in Au & Beck's examples) and keeps ξ_i with
probability min(1, φ(ξ_i)/φ(z_i)), else z_i. The candidate so formed is accepted if
g(candidate) ≤ b_j, otherwise the chain repeats z. A candidate equal to z (every
component kept at z_i) is not evaluated. All chains take their step together, so one
step is one call of g on at most Nc points.

A run as a generator (``subset_run``): the run above, with every call of g replaced by a
``yield`` of the points (an ``Ask``) and the values sent back. ``subset_simulation``
drives it with g; :mod:`hmc_jax.robust.lockstep` drives several runs at once and
evaluates their asks together in engine batches. The random stream and every decision
depend only on the seed and the values sent, so a run gives the same samples, thresholds
and estimate however its asks are grouped.

Coefficient of variation (§5): the factor P_j estimated at level j has

    δ_j² = (1 - P_j) / (P_j N) · (1 + γ_j),
    γ_j  = 2 Σ_{k=1}^{Ns-1} (1 - k/Ns) ρ_j(k),   ρ_j(k) = R_j(k) / R_j(0),
    R_j(k) = 1/(N - k·Nc) Σ_chains Σ_{l=1}^{Ns-k} I_l I_{l+k}  -  P_j²,

with I_l the indicator of the level's event along a chain of Ns = 1/p0 states
(γ_0 = 0: level 0 samples are independent). The levels are treated as uncorrelated,
δ² ≈ Σ_j δ_j². The levels' estimates are in fact positively correlated (each level's
chains start from the previous level's samples), so this tends to be optimistic; with
fully correlated levels δ would be Σ_j δ_j, the bound Au & Beck give. The 95 % interval is
lognormal: p·exp(±1.96 √ln(1 + δ²)), which stays positive and is asymmetric for the
large δ of small probabilities.

Values of g: -inf is a failure (below every threshold); nan is read as +inf (not a
failure, never inside a conditional domain) — a failed evaluation is not evidence of
failure. The raw values are kept in ``SubsetResult.g``.

Ties: when more than p0·N samples tie at the p0-quantile b_j (a plateau: in an
aerodynamic study the margin of most draws is set by a requirement no dispersion
moves, the first step's commanded deflection), the next conditional domain is the
strict {g < b_j}: its m < p0·N samples below the plateau seed m chains of
⌈N/m⌉ states each, and the level's factor is m/N_j (N_j: that level's sample count,
N or slightly more). Without ties the domain is {g ≤ b_j}, p0·N chains of 1/p0 states
(Au & Beck's scheme exactly). If the p0-quantile is -inf (a plateau of worst failures
holds more than p0 of the level), b_j ≤ 0 and the level is the last. No sample below a
plateau, or a threshold that rises, stops the run (``stopped="stalled"``).

Stopping short: when ``max_levels``, ``budget`` or a stall stops the run before a
threshold reached 0, ``converged`` is False and ``probability`` is the estimate of
P(g ≤ b_last) for the last threshold reached: an upper bound on p_f, not an estimate
of it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Generator, Sequence

import numpy as np

STOPPED = ("threshold", "max_levels", "budget", "stalled")
"""Why a run ended: a threshold reached 0 (converged), or it stopped short."""

Z95 = 1.959963984540054
"""Φ⁻¹(0.975)."""


@dataclass(frozen=True)
class Level:
    """One level of a subset simulation, from its own N samples.

    threshold:   b_j, the p0-quantile of g at this level; 0.0 at the last level
    probability: P_j, the conditional probability P(g ≤ b_j | g ≤ b_{j-1}) (last level:
                 P(g < 0 | g ≤ b_{j-1})) estimated by the fraction of its samples
    cov:         δ_j = √((1 - P_j)/(P_j N)·(1 + γ_j)); inf when P_j = 0
    gamma:       γ_j, the chain correlation factor (0 at level 0)
    acceptance:  fraction of Markov-chain steps that moved to a new state while
                 generating this level's samples (nan at level 0)
    evaluations: evaluations of g spent generating this level's samples
    """

    threshold: float
    probability: float
    cov: float
    gamma: float
    acceptance: float
    evaluations: int


@dataclass(frozen=True)
class SubsetResult:
    """A subset simulation's estimate and every evaluation it made.

    probability: p_f (or, when not converged, P(g ≤ b_last) ≥ p_f)
    cov:         √Σ δ_j²
    interval:    95 % lognormal interval
    levels:      one ``Level`` per level, level 0 first
    z:           (n, d) every evaluated point, in evaluation order
    g:           (n,) g there, as returned
    level:       (n,) int, the level whose samples the point was generated for
    chain:       (n,) int, its Markov chain within that level (-1 at level 0)
    batch:       (n,) int, the index of the call of g that evaluated it
    evaluations: n
    converged:   a threshold reached 0
    stopped:     one of ``STOPPED``
    """

    probability: float
    cov: float
    interval: tuple[float, float]
    levels: tuple[Level, ...]
    z: np.ndarray
    g: np.ndarray
    level: np.ndarray
    chain: np.ndarray
    batch: np.ndarray
    evaluations: int
    converged: bool
    stopped: str


@dataclass(frozen=True)
class Ask:
    """The points a run needs g at before it can go on (one call of g in
    ``subset_simulation``); no points while the run waits for a budget answer.

    z:     (k, d) the points, a copy the consumer may keep
    level: the level they are generated for (0: the plain samples)
    chain: (k,) int, each point's Markov chain within that level (-1 at level 0)
    """

    z: np.ndarray
    level: int
    chain: np.ndarray


def subset_simulation(g: Callable[[np.ndarray], np.ndarray], d: int, *,
                      n_per_level: int = 1000, p0: float = 0.1, seed: int = 0,
                      max_levels: int = 20, proposal_scale: float = 1.0,
                      budget: int | None = None) -> SubsetResult:
    """Estimate P(g(z) < 0), z ~ N(0, I_d), by subset simulation.

    g:              ``g(Z) -> values``, Z of shape (m, d), values of shape (m,)
    d:              dimension, >= 1
    n_per_level:    N, samples per level; p0·N must be an integer >= 1
    p0:             conditional probability per level, in (0, 1); 1/p0 an integer
    seed:           non-negative int; the same seed gives the same run bit for bit
    max_levels:     at most this many levels, level 0 included
    proposal_scale: half-width of the uniform component proposal, > 0
    budget:         at most this many evaluations of g (at least N); a level that
                    could exceed it is not started
    """
    _check(d, n_per_level, p0, max_levels, proposal_scale, budget)
    afford = None if budget is None else (lambda count, cost: count + cost <= budget)
    run = subset_run(d, n_per_level=n_per_level, p0=p0, seed=seed, max_levels=max_levels,
                     proposal_scale=proposal_scale, afford=afford)
    ask = next(run)
    while True:
        try:
            ask = run.send(g(ask.z))
        except StopIteration as stop:
            return stop.value


def subset_run(d: int, *, n_per_level: int = 1000, p0: float = 0.1, seed: int = 0,
               max_levels: int = 20, proposal_scale: float = 1.0,
               afford: Callable[[int, int], bool | None] | None = None
               ) -> Generator[Ask, np.ndarray, SubsetResult]:
    """``subset_simulation`` as a generator: it yields an ``Ask``, is sent g at its
    points (an (k,) array, raw: nan allowed), and returns the ``SubsetResult``.

    afford: ``afford(count, cost)``, asked before each level after the first, with the
            run's evaluations so far and the most the level can take, m·(⌈N/m⌉ - 1)
            (≤ N - 1): True starts the level, False stops the run (``"budget"``), None
            (not known yet) makes the run yield an ``Ask`` with no points and ask again
            when sent anything. None: no limit.
    The other arguments as ``subset_simulation``'s, checked here.
    """
    n, _, _ = _check(d, n_per_level, p0, max_levels, proposal_scale, None)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed = {seed!r}: must be a non-negative integer")
    return _run(d, n, p0, seed, max_levels, proposal_scale, afford)


def _run(d, n, p0, seed, max_levels, proposal_scale, afford):
    """The body of ``subset_run`` (a generator; its arguments checked)."""
    rng = np.random.Generator(np.random.PCG64(seed))
    log = _Log()

    z = rng.standard_normal((n, d))
    values = yield from log.ask(z, level=0, chain=np.full(n, -1))
    evaluations, acceptance, shape = n, math.nan, None
    levels: list[Level] = []
    stopped = "max_levels"
    while True:
        j, size = len(levels), len(values)
        k = max(int(round(p0 * size)), 1)
        order = np.argsort(values, kind="stable")
        b = float(values[order[k - 1]])
        last = b <= 0.0
        # A plateau of equal values at the p0-quantile (a requirement that no dispersion
        # moves sets the margin of most draws): the next domain is {g < b}, seeded by the
        # m < k samples strictly below it, and its factor is m / size.
        strict = not last and int(np.sum(values <= b)) > k and bool(np.any(values < b))
        stuck = not last and int(np.sum(values <= b)) > k and not strict  # none below
        hits = values < 0.0 if last else (values < b if strict else values <= b)
        p = float(hits.mean())
        gamma = 0.0 if shape is None else _gamma(hits.reshape(shape))
        cov = math.sqrt((1.0 - p) / (p * size) * (1.0 + gamma)) if p > 0 else math.inf
        levels.append(Level(0.0 if last else b, p, cov, gamma, acceptance, evaluations))
        if last:
            stopped = "threshold"
            break
        if stuck or (j > 0 and b > levels[j - 1].threshold) or (
                j > 0 and b == levels[j - 1].threshold and not strict):
            stopped = "stalled"
            break
        if j + 1 >= max_levels:
            stopped = "max_levels"
            break
        m = int(hits.sum())
        length = -(-n // m)  # ceil(N / m): every chain as long, about N new samples
        if afford is not None:
            while (ok := afford(log.count, m * (length - 1))) is None:
                yield Ask(np.empty((0, d)), j + 1, np.empty(0, dtype=int))
            if not ok:
                stopped = "budget"
                break
        seeds = order[:m]
        z, values, evaluations, acceptance = yield from _chains(
            z[seeds], values[seeds], b, length, proposal_scale, rng, log, j + 1, strict)
        shape = (m, length)

    probability = float(np.prod([lv.probability for lv in levels]))
    total_cov = math.sqrt(sum(lv.cov ** 2 for lv in levels))
    z_all, g_all, level, chain, batch = log.arrays(d)
    return SubsetResult(
        probability=probability, cov=total_cov,
        interval=lognormal_interval(probability, total_cov), levels=tuple(levels),
        z=z_all, g=g_all, level=level, chain=chain, batch=batch,
        evaluations=log.count, converged=stopped == "threshold", stopped=stopped)


def combine(results: Sequence[SubsetResult]) -> tuple[float, float, tuple[float, float]]:
    """Pool k independent converged runs: their mean p̄ = Σ p_i / k, its CoV
    √(Σ (δ_i p_i)²) / k / p̄, and the 95 % lognormal interval.

    A run with p_i = 0 has an unknown spread (δ_i = inf), which makes the pooled CoV inf.
    """
    if len(results) == 0:
        raise ValueError("results is empty: combine needs at least one run")
    for i, r in enumerate(results):
        if not r.converged:
            raise ValueError(f"results[{i}].converged = False (stopped={r.stopped!r}): "
                             "only converged runs estimate p_f; the others are upper bounds")
    p = np.array([r.probability for r in results])
    sd = np.array([math.inf if r.probability == 0 else r.cov * r.probability
                   for r in results])
    mean = float(p.mean())
    cov = math.inf if mean == 0 else float(math.sqrt(np.sum(sd ** 2)) / len(p) / mean)
    return mean, cov, lognormal_interval(mean, cov)


def lognormal_interval(p: float, cov: float) -> tuple[float, float]:
    """95 % interval p·exp(±1.96 √ln(1 + δ²)) of a lognormal with mean p and CoV δ;
    (0, inf) when p = 0 or δ is not finite."""
    if p <= 0 or not math.isfinite(cov):
        return 0.0, math.inf
    half = Z95 * math.sqrt(math.log1p(cov ** 2))
    return p * math.exp(-half), p * math.exp(half)


def _chains(seeds_z, seeds_g, b, chain_length, scale, rng, log, level, strict=False):
    """Run the Nc chains of the next level from their seeds, all chains one step at a
    time (a generator: one ``Ask`` per step); return its samples (chain-major: chain
    c's states are rows c·Ns … c·Ns+Ns-1), their g, the evaluations spent and the
    acceptance rate."""
    n_chains, d = seeds_z.shape
    cur_z, cur_g = seeds_z.copy(), seeds_g.copy()
    out_z = np.empty((n_chains, chain_length, d))
    out_g = np.empty((n_chains, chain_length))
    out_z[:, 0], out_g[:, 0] = cur_z, cur_g
    start, moves = log.count, 0
    for step in range(1, chain_length):
        xi = cur_z + scale * rng.uniform(-1.0, 1.0, size=cur_z.shape)
        # φ(ξ)/φ(z) = exp((z² - ξ²)/2), per component
        keep = rng.random(cur_z.shape) < np.exp(np.minimum(0.5 * (cur_z ** 2 - xi ** 2), 0.0))
        candidate = np.where(keep, xi, cur_z)
        changed = np.flatnonzero(keep.any(axis=1))
        if changed.size:
            g_new = yield from log.ask(candidate[changed], level=level, chain=changed)
            ok = g_new < b if strict else g_new <= b
            cur_z[changed[ok]], cur_g[changed[ok]] = candidate[changed[ok]], g_new[ok]
            moves += int(ok.sum())
        out_z[:, step], out_g[:, step] = cur_z, cur_g
    acceptance = moves / (n_chains * (chain_length - 1))
    return (out_z.reshape(-1, d), out_g.reshape(-1), log.count - start, acceptance)


def _gamma(hits: np.ndarray) -> float:
    """γ of §5 from the indicators of Nc chains × Ns states (rows are chains)."""
    n_chains, ns = hits.shape
    p = hits.mean()
    r0 = p * (1.0 - p)
    if r0 == 0:
        return 0.0        # every indicator equal: no variance to correlate
    x = hits.astype(float)
    gamma = 0.0
    for k in range(1, ns):
        r_k = np.sum(x[:, :-k] * x[:, k:]) / (n_chains * (ns - k)) - p * p
        gamma += 2.0 * (1.0 - k / ns) * r_k / r0
    return float(gamma)


class _Log:
    """Every evaluation of g, in order, with its level, chain and call index."""

    def __init__(self):
        self.z, self.g, self.level, self.chain, self.batch = [], [], [], [], []
        self.count = 0

    def ask(self, z: np.ndarray, *, level: int, chain: np.ndarray):
        """Yield the ``Ask`` for z, record the values sent back; return them with nan
        read as +inf (a generator)."""
        raw = np.asarray((yield Ask(z.copy(), level, np.asarray(chain).copy())), dtype=float)
        if raw.shape != (len(z),):
            raise ValueError(f"g returned shape {raw.shape} for {len(z)} points: "
                             f"must be ({len(z)},), one value per point")
        self.batch.append(np.full(len(z), len(self.z)))
        self.z.append(z.copy())
        self.g.append(raw)
        self.level.append(np.full(len(z), level))
        self.chain.append(np.asarray(chain))
        self.count += len(z)
        return np.where(np.isnan(raw), math.inf, raw)

    def arrays(self, d: int):
        return (np.concatenate(self.z).reshape(-1, d), np.concatenate(self.g),
                np.concatenate(self.level), np.concatenate(self.chain),
                np.concatenate(self.batch))


def _check(d, n, p0, max_levels, scale, budget) -> tuple[int, int, int]:
    """Validated (N, Nc, Ns)."""
    def integer(name, value, minimum, why=""):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
            raise ValueError(f"{name} = {value!r}: must be an integer >= {minimum}{why}")
        return int(value)

    d = integer("d", d, 1)
    n = integer("n_per_level", n, 2)
    max_levels = integer("max_levels", max_levels, 1)
    if not (isinstance(p0, (int, float)) and 0.0 < p0 < 1.0):
        raise ValueError(f"p0 = {p0!r}: must be a number in (0, 1)")
    chain_length = round(1.0 / p0)
    if abs(chain_length * p0 - 1.0) > 1e-9:
        raise ValueError(f"p0 = {p0!r}: 1/p0 = {1.0 / p0:.6g} must be an integer "
                         "(the length of each Markov chain)")
    n_chains = round(p0 * n)
    if abs(n_chains - p0 * n) > 1e-9 or n_chains < 1:
        raise ValueError(f"n_per_level = {n}: p0·n_per_level = {p0 * n:.6g} must be a "
                         f"positive integer (the number of chains); with p0 = {p0} use a "
                         f"multiple of {chain_length}")
    if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
        raise ValueError(f"proposal_scale = {scale!r}: must be a finite number > 0")
    if budget is not None:
        integer("budget", budget, n, " (level 0 alone is n_per_level evaluations)")
    return n, n_chains, chain_length
