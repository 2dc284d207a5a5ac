"""Wall times of several JAX programs measured side by side in one process."""
from __future__ import annotations

import time

import jax


def in_turn(run: dict, repeat: int) -> tuple[dict, dict]:
    """``(first, times)``: each callable of ``run`` called once (compile and run, seconds
    in ``first``), then all of them ``repeat`` times in turn (``times[name]``: a list), so
    a drift of the machine's load falls on every program alike. Results are waited for
    (``jax.block_until_ready``)."""
    first, times = {}, {k: [] for k in run}
    for k, f in run.items():
        t = time.perf_counter()
        jax.block_until_ready(f())
        first[k] = time.perf_counter() - t
    for _ in range(repeat):
        for k, f in run.items():
            t = time.perf_counter()
            jax.block_until_ready(f())
            times[k].append(time.perf_counter() - t)
    return first, times


__all__ = ["in_turn"]
