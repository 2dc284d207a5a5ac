"""Where the time of one batched JAX LMI solve goes, per instance (wall time, this machine).

    python benchmarks/lmi_cost.py [--n 3072] [--json OUT.json]

Instances: benchmarks/crossval_lmi.py's draw (the paper's per-channel problems over the
dispersion ranges), solved cold once (16+ iterations) and then timed warm on the next
closed-loop state, with the engine's solver settings (``hmc_jax.assemble``). Pieces, each
a separately jitted, vmapped program over all instances (the time of a piece includes
the pieces above it, so the differences are the costs): ``blocks`` (normalise and the
affine basis of every LMI), ``init`` (+ the warm start), ``step`` (+ one interior-point
iteration), and ``cert`` (blocks + the eigenvalue certificate), then the full warm solve.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import hmc_jax  # noqa: F401,E402  (float64)
from crossval_lmi import WU, WX, draw, kw_of, next_state  # noqa: E402
from hmc_jax.lmi import _jax_api as api, _jax_ipm as ipm  # noqa: E402
from hmc_jax.lmi._jax_problem import (affine_blocks, barrier_parameter, normalise,  # noqa: E402
                                      problem_from_arrays, structure)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=3072)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    inst = draw(args.n, seed=0, infeasible_frac=0.0)
    cfg = api.JaxConfig(ipm=ipm.IPMConfig(max_iter=16, cold_iter=30, unroll=True))

    def prob(A, B, x, umax, ymax):
        kw = kw_of({"umax": umax, "ymax": ymax})
        kw["umax"] = jnp.reshape(kw["umax"], (1,))
        return problem_from_arrays(A[None], B[None], x, WX, WU, **kw)

    args_of = lambda d: tuple(jnp.asarray(d[k]) for k in ("A", "B", "x", "umax", "ymax"))  # noqa: E731
    w0 = api.warm_init(prob(*(a[0] for a in args_of(inst))))
    W = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (args.n,) + v.shape), w0)
    solve = jax.jit(jax.vmap(lambda A, B, x, u, y, w: api.solve(prob(A, B, x, u, y), w, cfg)))
    res, W1 = solve(*args_of(inst), W)
    nxt = next_state(inst, np.asarray(res.K), np.random.default_rng(1))
    a2 = args_of(nxt)

    def timeit(f):
        jax.block_until_ready(f(*a2, W1))
        t = time.perf_counter()
        for _ in range(3):
            jax.block_until_ready(f(*a2, W1))
        return (time.perf_counter() - t) / 3 / args.n * 1e6

    def piece(which, A, B, x, u, y, w):
        p = prob(A, B, x, u, y)
        st = structure(p)
        data, s, wt = normalise(p)
        groups, _ = affine_blocks(st, data, cfg.ipm.margin)
        if which == "blocks":
            return groups
        if which == "cert":
            return api.certificate_jax(st, data, api._warm_point(st, p, w, s, wt)[0],
                                       cfg.ipm.jacobi_sweeps)[1]
        v0, ok = api._warm_point(st, p, w, s, wt)
        Z0 = api._rescale_dual(groups, w.Z, jnp.where(ok, w.s, s) / s)
        state = ipm.init_state(groups, v0, ok, Z0, ok, cfg.ipm, st.a_index)
        if which == "init":
            return state
        return ipm.step(groups, state, cfg.ipm, barrier_parameter(groups), st.a_index)

    out = {"instances": args.n, "device": str(jax.devices()[0]),
           "cold_certified_share": float(np.mean(np.asarray(res.status) == 0))}
    for which in ("blocks", "init", "step", "cert"):
        out[f"us_per_instance_{which}"] = timeit(jax.jit(jax.vmap(
            lambda *a, _w=which: piece(_w, *a))))
    out["us_per_instance_full_warm_solve"] = timeit(solve)
    resw, _ = solve(*a2, W1)
    out["warm_iterations_mean"] = float(np.mean(np.asarray(resw.iterations)))
    text = json.dumps(out, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")


if __name__ == "__main__":
    main()
