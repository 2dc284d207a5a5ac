"""The CPU kernel's two calls at each vector width and instruction set, on one machine.

    python benchmarks/kernel_lanes.py [--n 750] [--repeats 7] [--json OUT.json]
        [--variants native:2,native:4,native:8,-msse2:2]

Each variant (``MARCH:LANES``: ``HMC_JAX_KERNEL_MARCH``, ``native`` for the default
``-march=native``, and ``HMC_JAX_KERNEL_LANES``) is built into a cache folder of its own
and timed in a fresh process (``spawn``: the kernel is registered once per process),
on the same data: ``benchmarks/crossval_lmi.py``'s draw of the paper's per-channel
problems, solved cold, then on the next closed-loop state a warm ``lmi.jax_solve`` (the
solve's loop in the kernel) and one ``lmi.track_step`` (the tracking step's Newton
step in the kernel), both µs per instance, best of ``--repeats``. Every variant's
results are compared bit for bit with the first's (``bitwise_same_as_first``): the
width changes how many instances share a vector, not any instance's arithmetic.
A narrower instruction set than the machine's (``-msse2`` on an AVX2 CPU, ``-mavx2
-mfma`` on an AVX-512 one) measures the other machines' widths here.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _measure(n: int, repeats: int, march: str, lanes: int, cache: str, dump: str, q):
    if march != "native":
        os.environ["HMC_JAX_KERNEL_MARCH"] = march
    os.environ["HMC_JAX_KERNEL_LANES"] = str(lanes)
    os.environ["HMC_JAX_KERNEL_CACHE"] = cache
    sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]
    import jax
    import jax.numpy as jnp
    import numpy as np

    import _machine
    import hmc_jax  # noqa: F401  (float64)
    from crossval_lmi import channel_problem, draw, instance_args, next_state
    from hmc_jax import lmi

    inst = draw(n, seed=0, infeasible_frac=0.0)
    cfg = lmi.JaxConfig(ipm=lmi.IPMConfig(max_iter=16, cold_iter=30, unroll=True, kernel="jax"))
    cfg_k = cfg._replace(ipm=cfg.ipm._replace(kernel="ffi"))

    prob, args_of = channel_problem, instance_args
    w0 = lmi.jax_warm_init(prob(*(a[0] for a in args_of(inst))))
    W = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (n,) + v.shape), w0)
    V = jax.vmap
    solve = jax.jit(V(lambda A, B, x, u, y, w: lmi.jax_solve(prob(A, B, x, u, y), w, cfg)))
    res, W1 = solve(*args_of(inst), W)
    a2 = args_of(next_state(inst, np.asarray(res.K), np.random.default_rng(1)))
    tc = lmi.TrackConfig(margin=cfg.ipm.margin, unroll=True, kernel="ffi")
    T1 = jax.jit(V(lambda A, B, x, u, y, w: lmi.track_from_warm(prob(A, B, x, u, y), w, tc)))(
        *args_of(inst), W1)
    solve_k = jax.jit(V(lambda A, B, x, u, y, w: lmi.jax_solve(prob(A, B, x, u, y), w, cfg_k)))
    track_k = jax.jit(V(lambda A, B, x, u, y, t: lmi.track_step(prob(A, B, x, u, y), t, tc)))

    def best(f, *a):
        out = jax.block_until_ready(f(*a))
        t_best = float("inf")
        for _ in range(repeats):
            t = time.perf_counter()
            jax.block_until_ready(f(*a))
            t_best = min(t_best, time.perf_counter() - t)
        return t_best / n * 1e6, out

    us_solve, out_s = best(solve_k, *a2, W1)
    us_track, out_t = best(track_k, *a2, T1)
    leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves((out_s, out_t))]
    np.savez(dump, *leaves)
    m = _machine.info()
    q.put({"march": march, "lanes": lanes, "kernel": m["lmi_kernel"],
           "us_per_instance_warm_solve": us_solve, "us_per_instance_track_step": us_track,
           "warm_iterations_mean": float(np.mean(np.asarray(out_s[0].iterations)))})


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=750)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--variants", default="native:2,native:4,native:8,-msse2:2")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    import numpy as np

    sys.path.insert(0, str(ROOT / "benchmarks"))
    import _machine

    ctx = mp.get_context("spawn")  # never fork a process that has imported JAX
    rows, first = [], None
    with tempfile.TemporaryDirectory() as tmp:
        for i, v in enumerate(args.variants.split(",")):
            march, lanes = v.rsplit(":", 1)
            q = ctx.Queue()
            dump = str(Path(tmp) / f"out-{i}.npz")
            p = ctx.Process(target=_measure, args=(args.n, args.repeats, march, int(lanes),
                                                   str(Path(tmp) / f"cache-{i}"), dump, q))
            p.start()
            row = q.get()
            p.join()
            got = np.load(dump)
            if first is None:
                first = got
            row["bitwise_same_as_first"] = all(
                np.array_equal(first[k], got[k], equal_nan=True) for k in first.files)
            print(json.dumps(row), flush=True)
            rows.append(row)
    out = {"instances": args.n, "repeats": args.repeats, "variants": rows,
           "machine": {"cpu": _machine.cpu()}}
    text = json.dumps(out, indent=2)
    if args.json:
        Path(args.json).write_text(text + "\n")


if __name__ == "__main__":
    main()
