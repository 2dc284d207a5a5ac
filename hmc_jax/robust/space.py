"""A study's dispersion space as the coordinates the search and subset simulation move in.

Every random dispersion (``study.dispersions.random_names()``, in that order) is one
coordinate; a point of either space maps to the unit-cube point ``u`` the campaign
samplers produce, and from there to parameter values by the dispersion's inverse CDF
(:func:`hmc_jax.campaign.draws.table_of_points`), so a point of the search, of subset
simulation and of a Monte Carlo draw all become a flight the same way.

- **Search coordinates** ``y`` (:meth:`Space.search_bounds`, :meth:`Space.from_search`),
  the box CMA-ES minimises over: a ``uniform`` dispersion's own unit interval
  (``u = y ∈ [0, 1]``); a ``normal`` one's standard normal coordinate ``z``, bounded to
  ``|z| ≤`` :data:`NORMAL_SEARCH_BOUND` (a worst case over an unbounded normal is at
  infinity; the bound is stated in every search's manifest); a ``truncnormal`` one's
  standard normal coordinate within its truncation ``z ∈ [(lo − μ)/σ, (hi − μ)/σ]``,
  ``u = (Φ(z) − Φ(a)) / (Φ(b) − Φ(a))``.
- **Standard normal coordinates** ``z ∈ R^d`` (:meth:`Space.from_normal`), the space of
  subset simulation: ``u = Φ(z)`` for every dispersion, so z ~ N(0, I) gives exactly
  the study's distribution (independent coordinates, as the samplers draw them).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

from ..campaign.sampling import TINY
from ..errors import StudyError

#: Search box half-width, in standard deviations, of an (untruncated) normal dispersion:
#: |z| ≤ 4 holds with probability 1 − 6.3e-5 per coordinate.
NORMAL_SEARCH_BOUND = 4.0


@dataclass(frozen=True)
class Space:
    """The random dispersions of a study: names, distributions, truncations."""

    names: tuple[str, ...]
    dists: tuple[str, ...]
    a: np.ndarray  # (d,) standardized lower truncation (truncnormal), else -inf
    b: np.ndarray  # (d,) standardized upper truncation

    @classmethod
    def of(cls, study) -> "Space":
        """The space of ``study``'s random dispersions; StudyError if it has none."""
        names = study.dispersions.random_names()
        if not names:
            raise StudyError(f"study {study.study.name!r}: no random dispersion (a "
                             "[dispersions] entry with dist 'uniform', 'normal' or "
                             "'truncnormal'): there is no space to search")
        ds = [getattr(study.dispersions, n) for n in names]
        a = np.array([(d.lo - d.mean) / d.std if d.dist == "truncnormal" else -np.inf
                      for d in ds])
        b = np.array([(d.hi - d.mean) / d.std if d.dist == "truncnormal" else np.inf
                      for d in ds])
        return cls(tuple(names), tuple(d.dist for d in ds), a, b)

    @property
    def d(self) -> int:
        return len(self.names)

    def search_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lower, upper)`` of the search box (module docstring)."""
        lo = np.where(np.array(self.dists) == "uniform", 0.0,
                      np.where(np.isfinite(self.a), self.a, -NORMAL_SEARCH_BOUND))
        hi = np.where(np.array(self.dists) == "uniform", 1.0,
                      np.where(np.isfinite(self.b), self.b, NORMAL_SEARCH_BOUND))
        return lo.astype(float), hi.astype(float)

    def from_search(self, y) -> np.ndarray:
        """Unit-cube points of search points ``y`` ((n, d)), clipped to [TINY, 1 − TINY]."""
        y = np.atleast_2d(np.asarray(y, float))
        uni = np.array(self.dists) == "uniform"
        fa, fb = stats.norm.cdf(self.a), stats.norm.cdf(self.b)
        u_norm = (stats.norm.cdf(y) - fa) / (fb - fa)
        return np.clip(np.where(uni, y, u_norm), TINY, 1.0 - TINY)

    def from_normal(self, z) -> np.ndarray:
        """Unit-cube points ``Φ(z)`` of standard normal points ``z`` ((n, d)), clipped."""
        return np.clip(stats.norm.cdf(np.atleast_2d(np.asarray(z, float))), TINY, 1.0 - TINY)
