"""Independent subset simulation runs advanced together, their evaluations grouped
into full engine batches.

Why: a Markov-chain step of one run is one call of g on at most Nc = p0·N points, and the
engine flies a fixed batch of Nc. On a plateau level (``subset`` module docstring, "Ties")
only m < Nc chains run, ⌈N/m⌉ states each: alone, every step is a batch padded from m to
Nc. The runs of ``hmc-jax rare`` (seeds seed, seed + 1, …) are independent, so the
free places of one run's batch can hold the next run's points.

What is pooled, and so what is estimated, is unchanged: the *sequential rule* of runs
one after another. Run k exists when runs 0..k-1 all converged, their pooled CoV
(``subset.combine``) is above the target, and the budget left, B - Σ_{i<k} n_i (n_i: run
i's evaluations), is at least N; run k's budget is that B - Σ_{i<k} n_i. The runs kept are
exactly those, each (``subset.subset_run``) the same samples, thresholds and estimate as
run alone with its seed and that budget: only how its evaluations are grouped into
batches changes.

Schedule (a function of the arguments and the values of g only, so a rerun asks for the
same batches in the same order; :class:`hmc_jax.robust.evaluate.Evaluator` then reads
them back): each batch takes the pending points of the runs in flight, oldest run first,
each run's ask (a level's plain samples, or one chain step) split across batches where
it does not fit; free places left are given to a new run (its level-0 samples), started
when its existence and budget are not yet excluded and its budget is certain:

    B - Σ_{i<k} U_i ≥ N     (start: certainly run k would have at least N left),
    B - Σ_{i<k} n_i < N     (never: certainly not),

with n_i the evaluations run i made so far and U_i the most it can make in all,
U_i = (evaluations committed: done plus the current level's m·(⌈N/m⌉ - 1)) +
(levels it may still start)·(N - 1), exact once it ends. A level's budget question
(``afford``) is answered the same way, and "not known yet" makes the run wait (no points)
until it is; the oldest unfinished run never waits (every earlier run has ended). The
oldest unfinished run not excluded is always one the sequential rule needs and its ask
goes first, so a batch never comes later than it would alone: there are at most as many
batches as run one after another, and fewer when the target needs more than one run.
The total, started runs included, stays within B (each run's commitments fit under B
minus the bounds of the runs before it).

Cost: a run started to fill a batch that the rule then does not need (an earlier run
reached the target, stopped short, or the budget excludes it) is stopped at once. Its
evaluations stay (they were flown, in places that would otherwise have been padding; the
driver writes them as rows of their run) but it is not pooled: pooling by which runs
happen to have ended would make the estimate depend on the schedule, and favour runs
with fewer levels (larger p), which end first.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .subset import Ask, SubsetResult, combine, subset_run


@dataclass(frozen=True)
class Pooled:
    """The runs of the sequential rule, and how their evaluations were batched.

    runs:      the runs kept (seeds seed, seed + 1, …), as ``subset_simulation`` gives
               each alone; the last one may have stopped short
    cancelled: evaluations of each run started after them and stopped, not needed
               (runs len(runs), len(runs) + 1, …)
    run:       (n,) int, every evaluation's run, in evaluation order
    level:     (n,) int, its level in that run
    chain:     (n,) int, its chain in that level (-1 at level 0)
    batch:     (n,) int, the index of the call of ``evaluate`` that evaluated it
    batches:   number of those calls
    """

    runs: tuple[SubsetResult, ...]
    cancelled: tuple[int, ...]
    run: np.ndarray
    level: np.ndarray
    chain: np.ndarray
    batch: np.ndarray
    batches: int


class _Flight:
    """One run in flight: its generator, what of its current ask is evaluated, and its
    budget bookkeeping (``count`` evaluations so far, ``bound`` the most in all)."""

    def __init__(self, gen, n: int, max_levels: int):
        self.gen, self.n, self.max_levels = gen, n, max_levels
        self.count, self.levels = 0, 1
        self.bound = n + (max_levels - 1) * (n - 1)
        self.result: SubsetResult | None = None
        self.cancelled = False
        self.ask: Ask = next(gen)
        self.taken, self.parts = 0, []

    @property
    def live(self) -> bool:
        return self.result is None and not self.cancelled

    @property
    def waiting(self) -> bool:
        return self.live and len(self.ask.z) == 0

    def take(self, room: int) -> Ask:
        """Up to ``room`` of the ask's points not yet handed out."""
        a, b = self.taken, min(self.taken + room, len(self.ask.z))
        self.taken = b
        return Ask(self.ask.z[a:b], self.ask.level, self.ask.chain[a:b])

    def tell(self, values: np.ndarray) -> None:
        """Values of the points last taken; the run goes on once its ask is complete."""
        self.parts.append(values)
        self.count += len(values)
        if self.taken == len(self.ask.z):
            self._send(np.concatenate(self.parts))

    def poll(self) -> None:
        """A waiting run asks its budget question again."""
        self._send(np.empty(0))

    def committed(self, count: int, cost: int) -> None:
        """A level of at most ``cost`` starts after ``count`` evaluations."""
        self.levels += 1
        self.bound = count + cost + (self.max_levels - self.levels) * (self.n - 1)

    def _send(self, values: np.ndarray) -> None:
        self.taken, self.parts = 0, []
        try:
            self.ask = self.gen.send(values)
        except StopIteration as stop:
            self.result = stop.value
            self.count = self.bound = stop.value.evaluations


def run_pooled(evaluate: Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
                                  np.ndarray], d: int, *, batch: int, n_per_level: int,
               p0: float, seed: int, max_levels: int, budget: int, target_cov: float,
               proposal_scale: float = 1.0) -> Pooled:
    """Subset simulation runs with seeds seed, seed + 1, … until the pooled CoV is at most
    ``target_cov``, a run stops short, or ``budget`` evaluations leave less than a level,
    their evaluations grouped as the module docstring says.

    evaluate: ``evaluate(z, run, level, chain) -> g`` on at most ``batch`` points
              (z (k, d); run, level, chain (k,) int), raw values of shape (k,)
    batch:    places per call, >= 1
    The others as ``subset.subset_simulation``'s (``budget`` for all runs together).
    """
    if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 1:
        raise ValueError(f"batch = {batch!r}: must be an integer >= 1")
    n = n_per_level
    flights: list[_Flight] = []
    kept: list[SubsetResult] = []
    limit = math.inf            # runs from this index on are not needed
    logs: list[tuple[np.ndarray, ...]] = []

    def certain(k: int, need: int) -> bool | None:
        """Whether run k has at least ``need`` of the budget (None: not known yet)."""
        if budget - sum(f.bound for f in flights[:k]) >= need:
            return True
        return False if budget - sum(f.count for f in flights[:k]) < need else None

    def afford_of(k: int):
        def afford(count: int, cost: int) -> bool | None:
            ok = certain(k, count + cost)
            if ok:
                flights[k].committed(count, cost)
            return ok
        return afford

    while True:
        for f in flights:      # oldest first: an answer can make a later one certain
            if f.waiting:
                f.poll()
        # the sequential rule, over the runs ended in order
        while len(kept) < limit:
            s = len(kept)
            if budget - sum(r.evaluations for r in kept) < n:
                limit = s
            elif s < len(flights) and flights[s].result is not None:
                r = flights[s].result
                kept.append(r)
                done = [x for x in kept if x.converged]
                if not r.converged or (done and combine(done)[1] <= target_cov):
                    limit = s + 1
            else:
                break
        for k, f in enumerate(flights):
            if f.result is not None and not f.result.converged:
                limit = min(limit, k + 1)    # a run stopped short: none after it is needed
            if k >= limit and f.live:
                f.cancelled = True
                f.gen.close()
        if len(kept) == limit:
            break
        room, parts = batch, []
        for k, f in enumerate(flights):
            if f.live and not f.waiting and room:
                part = f.take(room)
                room -= len(part.z)
                parts.append((k, f, part))
        while room and len(flights) < limit and not any(f.waiting for f in flights):
            k = len(flights)
            start = certain(k, n)
            if start is False:
                limit = k
            if not start:
                break
            flights.append(_Flight(subset_run(
                d, n_per_level=n, p0=p0, seed=seed + k, max_levels=max_levels,
                proposal_scale=proposal_scale, afford=afford_of(k)), n, max_levels))
            part = flights[k].take(room)
            room -= len(part.z)
            parts.append((k, flights[k], part))
        if not parts:   # the oldest run the rule needs never waits (module docstring)
            raise RuntimeError("lockstep: no run can go on")   # a bug
        z = np.concatenate([p.z for _, _, p in parts])
        run = np.concatenate([np.full(len(p.z), k) for k, _, p in parts])
        level = np.concatenate([np.full(len(p.z), p.level) for _, _, p in parts])
        chain = np.concatenate([p.chain for _, _, p in parts]).astype(int)
        values = np.asarray(evaluate(z, run, level, chain), dtype=float)
        if values.shape != (len(z),):
            raise ValueError(f"evaluate returned shape {values.shape} for {len(z)} points: "
                             f"must be ({len(z)},), one value per point")
        logs.append((run, level, chain, np.full(len(z), len(logs))))
        a = 0
        for _, f, p in parts:
            f.tell(values[a:a + len(p.z)])
            a += len(p.z)

    arrays = [np.concatenate([x[i] for x in logs]) if logs else np.empty(0, int)
              for i in range(4)]
    return Pooled(runs=tuple(kept), cancelled=tuple(f.count for f in flights[len(kept):]),
                  run=arrays[0], level=arrays[1], chain=arrays[2], batch=arrays[3],
                  batches=len(logs))
