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

Derivatives (:meth:`Space.search_derivative`, :meth:`Space.normal_derivative`): the map
from either space to the values is coordinate-wise, so its Jacobian is diagonal, and a
derivative ∂m/∂p_j of the engine (:func:`hmc_jax.campaign.gradients.jacobian`, per unit
of value) becomes ∂m/∂y_j = ∂m/∂p_j · dp_j/dy_j (or dz_j). With F the dispersion's
inverse CDF (:func:`hmc_jax.campaign.sampling.ppf`) and φ, Φ the standard normal
density and CDF:

- search coordinates: ``uniform`` p = lo + (hi − lo)·y, dp/dy = hi − lo; ``normal``
  p = μ + σy, dp/dy = σ; ``truncnormal`` p = μ + σ·Φ⁻¹(Φ(a) + u(Φ(b) − Φ(a))) with
  u = (Φ(y) − Φ(a))/(Φ(b) − Φ(a)), that is p = μ + σy again: dp/dy = σ;
- standard normal coordinates, u = Φ(z): ``uniform`` p = lo + (hi − lo)Φ(z),
  dp/dz = (hi − lo)·φ(z); ``normal`` p = μ + σz, dp/dz = σ; ``truncnormal`` with
  t = (p − μ)/σ, Φ(t) = Φ(a) + Φ(z)(Φ(b) − Φ(a)), so φ(t) dt = (Φ(b) − Φ(a)) φ(z) dz
  and dp/dz = σ·(Φ(b) − Φ(a))·φ(z)/φ(t).

Where u is clipped to [TINY, 1 − TINY] (|z| beyond about 8.1) the map is constant and
the derivative is 0, as the clipped map's is.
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
    width: np.ndarray  # (d,) hi − lo of a uniform dispersion, else nan
    std: np.ndarray    # (d,) σ of a normal or truncnormal dispersion, else nan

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
        width = np.array([d.hi - d.lo if d.dist == "uniform" else np.nan for d in ds])
        std = np.array([d.std if d.dist != "uniform" else np.nan for d in ds], float)
        return cls(tuple(names), tuple(d.dist for d in ds), a, b, width, std)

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

    def search_derivative(self, y) -> np.ndarray:
        """``dp/dy`` ((n, d)) of the values at search points ``y`` (module docstring)."""
        y = np.atleast_2d(np.asarray(y, float))
        uni = np.array(self.dists) == "uniform"
        # the coordinate map is affine in y (the clip to [TINY, 1 − TINY] moves a uniform
        # by (hi − lo)·2**-53 at most): the same derivative everywhere in the box
        return np.broadcast_to(np.where(uni, self.width, self.std), y.shape).copy()

    def normal_derivative(self, z) -> np.ndarray:
        """``dp/dz`` ((n, d)) of the values at standard normal points ``z`` (module
        docstring); 0 where ``Φ(z)`` is clipped."""
        z = np.atleast_2d(np.asarray(z, float))
        dists = np.array(self.dists)
        pz = stats.norm.pdf(z)
        fa, fb = stats.norm.cdf(self.a), stats.norm.cdf(self.b)
        # t: the standardized truncnormal value, Φ(t) = Φ(a) + Φ(z)(Φ(b) − Φ(a))
        u = self.from_normal(z)
        with np.errstate(invalid="ignore", divide="ignore"):
            t = stats.norm.ppf(fa + u * (fb - fa))
            trunc = self.std * (fb - fa) * pz / stats.norm.pdf(t)
        out = np.where(dists == "uniform", self.width * pz,
                       np.where(dists == "normal", self.std, trunc))
        clipped = (u <= TINY) | (u >= 1.0 - TINY)
        return np.where(clipped, 0.0, out)
