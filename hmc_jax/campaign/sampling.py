"""Unit-cube points of a campaign's draws, and their map to each distribution.

A draw is a point ``u`` in the open unit cube (one coordinate per dispersed, non-fixed
parameter), mapped to the parameter by the target distribution's inverse CDF. How ``u``
depends on (seed, draw index) is the sampler's whole contract (docs/dispersions.md):

- ``mc``: coordinate of parameter NAME of draw i is
  ``jax.random.uniform(fold_in(fold_in(PRNGKey(seed), i), code(NAME)))``, with
  ``code(NAME) = crc32(NAME) & 0x7fffffff``: a function of (seed, i, NAME) only, so a
  draw replays alone and adding or removing another dispersion leaves it unchanged.
- ``sobol``: point i of ``scipy.stats.qmc.Sobol(d, scramble=True, rng=seed)``, reached
  with ``fast_forward(i)``: a function of (seed, d, i).
- ``lhs``: row i of ``scipy.stats.qmc.LatinHypercube(d, rng=seed).random(total)``: a
  function of (seed, d, total, i); the design size is part of the campaign's identity.
- ``saltelli``: row i of SALib's Saltelli design for first-order and total Sobol'
  indices, ``SALib.sample.sobol.sample(unit cube, N, calc_second_order=False,
  scramble=True, seed=seed)`` with ``N = total/(d + 2)`` (blocks of d + 2 rows: A, the
  d matrices AB_j, B); a function of (seed, d, total, i).

Everything here runs on the host, before the jitted closed loop.
"""
from __future__ import annotations

import functools
import warnings
import zlib

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats
from scipy.stats import qmc

from ..errors import SamplingError

#: Unit-cube coordinates are clipped to [TINY, 1 − TINY], so inverse CDFs stay finite
#: (a scrambled Sobol' or mc coordinate can be exactly 0).
TINY = 2.0 ** -53


def stream_code(name: str) -> int:
    """The mc stream of parameter NAME: ``crc32(NAME) & 0x7fffffff``."""
    return zlib.crc32(name.encode()) & 0x7FFFFFFF


@jax.jit
def _mc(seed, draws, codes):
    key = jax.random.PRNGKey(seed)

    def one(i):
        k = jax.random.fold_in(key, i)
        return jax.vmap(lambda c: jax.random.uniform(jax.random.fold_in(k, c),
                                                     dtype=jnp.float64))(codes)

    return jax.vmap(one)(draws)


def mc_points(seed: int, draws: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
    """(B, d) independent uniforms, column j from parameter ``names[j]``'s stream."""
    if len(draws) == 0 or not names:
        return np.zeros((len(draws), len(names)))
    codes = np.array([stream_code(n) for n in names], dtype=np.uint32)
    u = np.asarray(_mc(np.uint32(seed), np.asarray(draws, dtype=np.uint32), codes))
    assert u.dtype == np.float64, "hmc_jax needs jax_enable_x64 (set on import)"
    return u


def sobol_points(seed: int, draws: np.ndarray, d: int) -> np.ndarray:
    """(B, d) points ``draws`` of the scrambled Sobol' sequence of ``seed``."""
    out = np.zeros((len(draws), d))
    if len(draws) == 0 or d == 0:
        return out
    engine = qmc.Sobol(d, scramble=True, rng=seed)
    order = np.argsort(draws, kind="stable")
    ordered = np.asarray(draws)[order]
    # One fast_forward per run of consecutive indices (a chunk is one run).
    for run in np.split(np.arange(len(ordered)), np.flatnonzero(np.diff(ordered) != 1) + 1):
        engine.reset()
        if ordered[run[0]] > 0:  # scipy's fast_forward(0) on a fresh engine fails
            engine.fast_forward(int(ordered[run[0]]))
        with warnings.catch_warnings():
            # Balance holds for the whole campaign (draws a power of 2), not per chunk.
            warnings.filterwarnings("ignore", message="The balance properties")
            out[order[run]] = engine.random(len(run))
    return out


#: ``lhs`` and ``saltelli`` build their whole design (draws × d float64 values) in
#: memory before any row is taken from it; ``mc`` and ``sobol`` compute a chunk's rows
#: alone and are bounded only by ``MAX_DRAWS``. 2**27 values is 1 GiB.
MAX_DESIGN_VALUES = 2 ** 27
#: samplers that hold their whole design in memory
WHOLE_DESIGN = ("lhs", "saltelli")


def max_design_draws(sampler: str, d: int) -> int | None:
    """The largest draw count whose ``sampler`` design of ``d`` columns fits in
    :data:`MAX_DESIGN_VALUES` (a multiple of d + 2 for ``saltelli``); None when the
    sampler computes each chunk's rows alone (no design held)."""
    if sampler not in WHOLE_DESIGN:
        return None
    most = MAX_DESIGN_VALUES // max(d, 1)
    return most - most % (d + 2) if sampler == "saltelli" else most


def check_design_size(sampler: str, d: int, total: int, what: str = "campaign.draws") -> None:
    """SamplingError naming ``what`` if the whole design of ``total`` draws cannot be held."""
    most = max_design_draws(sampler, d)
    if most is not None and total > most:
        raise SamplingError(
            f"{what} = {total!r}: the {sampler!r} sampler builds its whole design in memory "
            f"({total} draws × {d} dispersed parameters × 8 bytes = "
            f"{total * d * 8 / 2 ** 30:.1f} GiB); at most {most} draws with d = {d} (a design "
            f"of at most {MAX_DESIGN_VALUES} values); use 'mc' or 'sobol', which sample each "
            "chunk alone, for more")


@functools.lru_cache(maxsize=2)
def _lhs_design(seed: int, d: int, total: int) -> np.ndarray:
    check_design_size("lhs", d, total)
    design = qmc.LatinHypercube(d, rng=seed).random(total)
    design.setflags(write=False)
    return design


def lhs_points(seed: int, draws: np.ndarray, d: int, total: int) -> np.ndarray:
    """(B, d) rows ``draws`` of the ``total``-point Latin hypercube of ``seed``."""
    if len(draws) == 0 or d == 0:
        return np.zeros((len(draws), d))
    return _lhs_design(seed, d, total)[np.asarray(draws)]


def saltelli_base(d: int, total: int) -> int:
    """``N`` of a Saltelli design of ``total`` rows in ``d`` dimensions, or SamplingError."""
    if d < 1 or total % (d + 2):
        raise SamplingError(f"campaign.draws = {total!r}: the 'saltelli' sampler needs a "
                         f"multiple of d + 2 = {d + 2} (d = {d} dispersed parameters), for "
                         f"instance {(d + 2) * 2 ** max(int(np.log2(max(total, 1) / (d + 2))), 1)}")
    return total // (d + 2)


@functools.lru_cache(maxsize=2)
def _saltelli_design(seed: int, d: int, total: int) -> np.ndarray:
    from SALib.sample import sobol as salib_sobol
    N = saltelli_base(d, total)
    check_design_size("saltelli", d, total)
    problem = {"num_vars": d, "names": [f"u{j}" for j in range(d)], "bounds": [[0.0, 1.0]] * d}
    with warnings.catch_warnings():  # N not a power of 2: SALib warns, the design stays valid
        warnings.filterwarnings("ignore", message="Convergence properties")
        design = salib_sobol.sample(problem, N, calc_second_order=False, scramble=True,
                                    seed=seed)
    design.setflags(write=False)
    return design


def unit_points(sampler: str, seed: int, draws: np.ndarray, names: tuple[str, ...],
                total: int) -> np.ndarray:
    """(B, len(names)) unit-cube points of draws ``draws``, clipped to [TINY, 1 − TINY]."""
    if sampler == "mc":
        u = mc_points(seed, draws, names)
    elif sampler == "sobol":
        u = sobol_points(seed, draws, len(names))
    elif sampler == "lhs":
        u = lhs_points(seed, draws, len(names), total)
    elif sampler == "saltelli":
        u = (_saltelli_design(seed, len(names), total)[np.asarray(draws)] if len(draws)
             else np.zeros((0, len(names))))
    else:
        raise SamplingError(f"sampler {sampler!r}: must be 'mc', 'lhs', 'sobol' or 'saltelli'")
    return np.clip(u, TINY, 1.0 - TINY)


def ppf(dispersion, u: np.ndarray) -> np.ndarray:
    """Inverse CDF of a :class:`~hmc_jax.study.Dispersion` at unit points ``u``."""
    d = dispersion
    if d.dist == "uniform":
        x = stats.uniform.ppf(u, loc=d.lo, scale=d.hi - d.lo)
    elif d.dist == "normal":
        return stats.norm.ppf(u, loc=d.mean, scale=d.std)
    elif d.dist == "truncnormal":
        a, b = (d.lo - d.mean) / d.std, (d.hi - d.mean) / d.std
        x = stats.truncnorm.ppf(u, a, b, loc=d.mean, scale=d.std)
    elif d.dist == "fixed":
        return np.full(np.shape(u), float(d.value))
    else:
        raise SamplingError(f"dist {d.dist!r}: unknown")
    return np.clip(x, d.lo, d.hi)  # rounding never leaves the validated range
