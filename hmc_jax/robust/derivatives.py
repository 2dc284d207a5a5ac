"""A limit state's value and gradient at points of the search or standard normal space:
the derivative flights of ``hmc-jax search --refine`` and ``hmc-jax rare --method form``.

A call takes unit-cube points ``u`` ((n, d), from :meth:`Space.from_search` or
:meth:`Space.from_normal`) and the derivative of the values with respect to the
caller's coordinates x (``dp/dx``, (n, d): :meth:`Space.search_derivative` or
:meth:`Space.normal_derivative`; the map is coordinate-wise, its Jacobian diagonal),
builds their draw table (:func:`hmc_jax.campaign.draws.table_of_points`), runs it in
batches of the fixed size ``batch`` (the last one padded with copies of its first
point, as :func:`hmc_jax.campaign.chunks.run_chunk` pads, so nothing recompiles) through
:func:`hmc_jax.campaign.gradients.jacobian` (forward mode through the closed loop), and
returns the rows (status, metrics, ``margin``, every ``margin_<name>``, as a campaign
writes them; ``draw`` numbers the evaluations from ``first``) with, for requirement r,

    ∂m_r/∂x_j = ∂m_r/∂p_j · dp_j/dx_j.

The limit state g is a margin column (``column``): ``margin_<name>``, one requirement's
own margin, whose gradient is that requirement's row; or ``margin``, the draw margin
m = min_r m_r. A minimum of smooth functions is differentiable wherever one of them
attains it alone, with that one's derivative, so the gradient of m at a point is the
row of the requirement attaining it there (``margin_requirement``; at a tie, the first
in table order, a one-sided derivative). A draw whose status is not ``ok`` has g = −inf
and a NaN gradient (its margins are −inf and :func:`~hmc_jax.campaign.gradients.jacobian`
gives it no derivative): a failing simulation is data, as in
:mod:`hmc_jax.robust.form`; a batch whose program raises gives such rows too (status
``error``), as :class:`hmc_jax.robust.evaluate.Evaluator` does.

Measurement noise: every point flies with the noise realisation of one draw index,
``noise_draw`` (``noise.run_key(seed, noise_draw)``), so that g is one deterministic
function of the coordinates an optimiser can follow (a new realisation per evaluation
would make it jump); the derivative holds that realisation fixed.

:func:`check_moves` refuses a start whose limit state no dispersion moves (a zero
gradient: the requirement attaining the minimum is plant-independent, such as the
first step's commanded aileron of the paper's study), naming the requirement and the
ones the dispersions do move there.

With a ``store`` folder (:meth:`Differentiator.attach`), every batch is a file
``derivs-A-B.parquet`` there (its rows and, as columns ``d:<requirement>:<coefficient>``,
its Jacobian per unit of value), written whole as it finishes and read back on a rerun
that asks for the same points (refused if it holds others): the derivative flights of a
killed FORM run are not flown again (:mod:`hmc_jax.robust.rare_form`).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import jax
import numpy as np
import pandas as pd

from ..campaign import draws as _draws, records
from ..campaign.gradients import check_differentiable, jacobian
from ..campaign.folder import KERNEL_COLUMN, read_parquet
from ..errors import CampaignError
from ..files import write_parquet
from ..loops.settings import engine_setup, lmi_kernel
from .evaluate import check_stored
from ..study.requirements import MARGIN_PREFIX, STATUS_REQUIREMENT, requirements


@dataclass(frozen=True)
class Derivatives:
    """What one call of :class:`Differentiator` returns, for n points.

    rows:         (n rows) the draw-table rows of the points (``run_chunk``'s columns)
    g:            (n,) the limit state (−inf where the status is not ok)
    gradient:     (n, d) ∂g/∂x (NaN where the status is not ok)
    jacobian:     (n, R, d) ∂m_r/∂x of every requirement r
    column:       the limit state's column (``margin`` or ``margin_<name>``)
    requirements: the R requirement names, in requirement-table order
    """

    rows: pd.DataFrame
    g: np.ndarray
    gradient: np.ndarray
    jacobian: np.ndarray
    column: str
    requirements: tuple[str, ...]


class Differentiator:
    """Runs points of ``study`` with derivatives, in batches of ``batch`` (host side)."""

    def __init__(self, study, seed: int, batch: int, column: str = "margin", setup=None,
                 flag: str = "--gradients", noise_draw: int = 0, first: int = 0):
        self.study, self.seed, self.batch, self.column = study, int(seed), int(batch), column
        self.noise_draw = int(noise_draw)
        self.names = check_differentiable(study, flag)
        self.requirements = tuple(r.name for r in requirements(study))
        if column != "margin" and column.removeprefix(MARGIN_PREFIX) not in self.requirements:
            raise ValueError(f"column = {column!r}: must be 'margin' or one of "
                             f"{[MARGIN_PREFIX + r for r in self.requirements]}")
        self._setup = setup
        self.count = int(first)  # the next row's draw index
        self.flown = 0   # simulations this process ran, padding copies included
        self.batches = 0  # batches evaluated (flown or read from the store)
        self.store: Path | None = None
        self._write = False
        # batches flown while attached read-only, written by attach(write=True)
        self._pending: list[tuple[str, pd.DataFrame]] = []

    def attach(self, store: str | Path, write: bool = True) -> None:
        """Read stored batches from ``store`` from now on and, with ``write``, store every
        batch flown there; ``write=False`` (before the caller holds the folder's lock)
        reads only and holds the batches flown, which ``write=True`` then writes."""
        self.store, self._write = Path(store), bool(write)
        if not write:
            return
        self.store.mkdir(parents=True, exist_ok=True)
        for name, table in self._pending:
            if not (self.store / name).exists():
                write_parquet(self.store / name, table)
        self._pending.clear()

    @property
    def setup(self):
        if self._setup is None:
            self._setup = engine_setup(self.study)
        return self._setup

    def __call__(self, u, dpdx) -> Derivatives:
        """Rows, limit state and gradients of points ``u`` ((n, d) unit cube) whose
        values move with the caller's coordinates as ``dpdx`` ((n, d))."""
        u = np.atleast_2d(np.asarray(u, float))
        dpdx = np.broadcast_to(np.asarray(dpdx, float), u.shape)
        ids = np.arange(self.count, self.count + len(u))
        # every row flies with the noise key of noise_draw (module docstring)
        table = _draws.table_of_points(self.study, u, np.full(len(u), self.noise_draw))
        parts = [self._batch(table.iloc[a:a + self.batch], ids[a:a + self.batch].tolist())
                 for a in range(0, len(ids), self.batch)]
        self.count += len(u)
        rows = pd.concat([p[0] for p in parts], ignore_index=True)
        J = np.concatenate([p[1] for p in parts]) * dpdx[:, None, :]  # (n, R, d)
        return Derivatives(rows, *self.limit_state(rows, J), J, self.column,
                           self.requirements)

    def limit_state(self, rows: pd.DataFrame, J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(g, ∂g/∂x)`` of rows and their requirement Jacobians (module docstring)."""
        g = rows[self.column].to_numpy(float)
        if self.column == "margin":
            active = rows["margin_requirement"].to_numpy(object)
        else:
            active = np.full(len(rows), self.column.removeprefix(MARGIN_PREFIX), object)
        grad = np.full((len(rows), J.shape[2]), np.nan)
        for i, name in enumerate(active):
            if name != STATUS_REQUIREMENT and np.isfinite(g[i]):
                grad[i] = J[i, self.requirements.index(name)]
        return g, grad

    def _batch(self, table: pd.DataFrame, part: list[int]):
        """``(rows, J (n, R, d) per unit of value)`` of the rows of ``table`` (evaluations
        ``part``), flown or read from the store (module docstring)."""
        name = f"derivs-{part[0]:06d}-{part[-1]:06d}.parquet"
        keys = [f"d:{r}:{m}" for r in self.requirements for m in self.names]
        n, R, d = len(part), len(self.requirements), len(self.names)
        path = None if self.store is None else self.store / name
        self.batches += 1
        if path is not None and path.exists():
            stored = read_parquet(path)
            check_stored(path, stored, part, list(self.names),
                         table[list(self.names)].to_numpy(float))
            J = stored[keys].to_numpy(float).reshape(n, R, d)
            return stored.drop(columns=keys), J
        rows, J = self._fly(table, part)
        both = pd.concat([rows, pd.DataFrame(J.reshape(n, R * d), columns=keys)], axis=1)
        if path is None:
            return rows, J
        if not self._write:
            self._pending.append((name, both))
            return rows, J
        write_parquet(path, both)
        both = read_parquet(path)  # as a resumed run reads it, dtypes included
        return both.drop(columns=keys), both[keys].to_numpy(float).reshape(n, R, d)

    def _fly(self, table: pd.DataFrame, part: list[int]):
        """One batch through the engine, padded with copies of its first row."""
        n, R, d = len(part), len(self.requirements), len(self.names)
        sub = table.iloc[list(range(n)) + [0] * (self.batch - n)].reset_index(drop=True)
        try:
            batch = _draws.engine_draws(self.study, sub, self.seed)
            out, J = jacobian(self.study, self.setup, batch,
                              sub[list(self.names)].to_numpy(float), self.names)
            out = jax.tree_util.tree_map(np.asarray, out)
            rows = records.outcome_rows(out, self.study, np.asarray(part + [part[0]] * (
                self.batch - n)))[:n]
            J = np.asarray(J)[:n]
        except Exception as exc:  # noqa: BLE001 - a failing batch is data, not a crash
            rows = pd.DataFrame({"draw": part, "status": records.ERROR, "passed": False,
                                 "error": f"{type(exc).__name__}: {exc}"})
            rows = records.with_margin(rows, self.study)
            J = np.full((n, R, d), np.nan)
        self.flown += self.batch
        rows.insert(1, "seed", self.seed)
        rows["batch_size"] = self.batch
        rows["batch_index"] = np.arange(n)
        rows["noise_draw"] = self.noise_draw
        # forward mode: the kernels' JVP is the pure-JAX iteration's, primal included
        rows[KERNEL_COLUMN] = lmi_kernel(self.setup.config, derivative=True)["label"]
        params = sub.iloc[:n].drop(columns="draw").reset_index(drop=True)
        rows = pd.concat([rows.iloc[:, :2], params, rows.iloc[:, 2:]], axis=1)
        return rows, J


def check_moves(d: Derivatives, i: int, flag: str, where: str) -> None:
    """CampaignError if the limit state's gradient at point ``i`` of ``d`` is zero (no
    dispersed coefficient moves it there), naming the requirement that holds it and the
    requirements the dispersions do move at that point."""
    grad = d.gradient[i]
    if not (np.all(np.isfinite(grad)) and not np.any(grad)):
        return
    if d.column == "margin":
        held = str(d.rows["margin_requirement"].iloc[i])
        what = f"the margin ({d.g[i]:.4g}) is held by requirement {held!r}, whose margin"
    else:
        held = d.column.removeprefix(MARGIN_PREFIX)
        what = f"the margin of --requirement {held!r} ({d.g[i]:.4g})"
    moved = [r for k, r in enumerate(d.requirements)
             if r != held and np.all(np.isfinite(d.jacobian[i, k])) and np.any(d.jacobian[i, k])]
    raise CampaignError(
        f"{flag}: at {where} {what} does not move with any dispersed coefficient (its "
        "gradient is zero), so there is no direction to follow; pass --requirement NAME "
        "with a requirement the dispersions move there: "
        + (", ".join(moved) if moved else "none does"))


__all__ = ["Derivatives", "Differentiator", "check_moves"]
