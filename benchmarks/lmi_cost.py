"""Where the time of one batched JAX LMI solve goes, per instance (wall time, this machine).

    python benchmarks/lmi_cost.py [--n 3072] [--json OUT.json]

Instances: benchmarks/crossval_lmi.py's draw (the paper's per-channel problems over the
dispersion ranges), solved cold once (16+ iterations) and then timed warm on the next
closed-loop state, with the engine's solver settings (``hmc_jax.loops.settings``). Pieces, each
a separately jitted, vmapped program over all instances (the time of a piece includes
the pieces above it, so the differences are the costs): ``blocks`` (normalise and the
affine basis of every LMI), ``init`` (+ the warm start), ``step`` (+ one interior-point
iteration), and ``cert`` (blocks + the eigenvalue certificate), then the full warm solve.

The path-following step of ``resolve = "tracking"`` (``lmi._jax_track``), from the
tracking state of the converged solve, on the next closed-loop state: ``track_step``
(the whole step: blocks, one fixed-gap Newton step, the pivot certificate, the gain),
and its pieces on the same data: ``newton`` (one Newton step), ``inv_factors`` (the
Cholesky factors and inverses of every S block), ``schur`` (+ the Schur complement),
``step_length`` (+ one step-length search), ``pivot_cert`` (Cholesky pivots of every LMI
at the point, from its affine basis: the certificate decision) against ``jacobi_cert``
(Jacobi eigenvalues of the same matrices).
``identifier``: ``benchmarks/identifier_cost.py`` (three channels, per draw-step).
The pieces are the pure-JAX ones (``kernel="jax"``); ``*_kernel``: the same whole
calls (the tracking step, the warm solve) with the CPU kernel (``lmi._kernel``), on the
same data in the same run.
Wall times on a shared 2-core CPU are noisy (±30 % between identical runs here): each
piece is the best of ``--repeats`` runs.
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
from crossval_lmi import channel_problem, draw, instance_args, next_state  # noqa: E402
from hmc_jax import lmi  # noqa: E402
from hmc_jax.lmi import pieces as P  # noqa: E402
from hmc_jax.lmi.pieces import (affine_blocks, barrier_parameter, evaluate,  # noqa: E402
                                normalise, structure)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=3072)
    ap.add_argument("--json", default=None)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    inst = draw(args.n, seed=0, infeasible_frac=0.0)
    # the pieces are the pure-JAX ones (kernel="jax"); the CPU kernel's whole calls are
    # timed beside them on the same data (``*_kernel``)
    cfg = lmi.JaxConfig(ipm=lmi.IPMConfig(max_iter=16, cold_iter=30, unroll=True, kernel="jax"))
    cfg_k = cfg._replace(ipm=cfg.ipm._replace(kernel="ffi"))

    prob, args_of = channel_problem, instance_args
    w0 = lmi.jax_warm_init(prob(*(a[0] for a in args_of(inst))))
    W = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (args.n,) + v.shape), w0)
    solve = jax.jit(jax.vmap(lambda A, B, x, u, y, w: lmi.jax_solve(prob(A, B, x, u, y), w, cfg)))
    res, W1 = solve(*args_of(inst), W)
    nxt = next_state(inst, np.asarray(res.K), np.random.default_rng(1))
    a2 = args_of(nxt)

    def timeit(f, *a):
        a = a or (*a2, W1)
        jax.block_until_ready(f(*a))
        best = float("inf")
        for _ in range(args.repeats):
            t = time.perf_counter()
            jax.block_until_ready(f(*a))
            best = min(best, time.perf_counter() - t)
        return best / args.n * 1e6

    def piece(which, A, B, x, u, y, w):
        p = prob(A, B, x, u, y)
        st = structure(p)
        data, s, wt = normalise(p)
        groups, _ = affine_blocks(st, data, cfg.ipm.margin)
        if which == "blocks":
            return groups
        if which == "cert":
            return P.certificate_jax(st, data, P.warm_point(st, p, w, s, wt)[0],
                                       cfg.ipm.jacobi_sweeps)[1]
        v0, ok = P.warm_point(st, p, w, s, wt)
        Z0 = P.rescale_dual(groups, w.Z, jnp.where(ok, w.s, s) / s)
        state = P.ipm_init_state(groups, v0, ok, Z0, ok, cfg.ipm, st.a_index)
        if which == "init":
            return state
        return P.ipm_step(groups, state, cfg.ipm, barrier_parameter(groups), st.a_index)

    out = {"instances": args.n, "device": str(jax.devices()[0]),
           "cold_certified_share": float(np.mean(np.asarray(res.status) == 0))}
    for which in ("blocks", "init", "step", "cert"):
        out[f"us_per_instance_{which}"] = timeit(jax.jit(jax.vmap(
            lambda *a, _w=which: piece(_w, *a))))
    out["us_per_instance_full_warm_solve"] = timeit(solve)
    resw, _ = solve(*a2, W1)
    out["warm_iterations_mean"] = float(np.mean(np.asarray(resw.iterations)))
    solve_k = jax.jit(jax.vmap(lambda A, B, x, u, y, w: lmi.jax_solve(prob(A, B, x, u, y), w,
                                                                      cfg_k)))
    out["us_per_instance_full_warm_solve_kernel"] = timeit(solve_k)
    resk, _ = solve_k(*a2, W1)
    out["warm_iterations_mean_kernel"] = float(np.mean(np.asarray(resk.iterations)))
    out["warm_status_same_kernel"] = bool(np.array_equal(np.asarray(resk.status),
                                                         np.asarray(resw.status)))

    # the path-following step and its pieces
    tc = lmi.TrackConfig(margin=cfg.ipm.margin, unroll=True, kernel="jax")
    T1 = jax.jit(jax.vmap(lambda A, B, x, u, y, w: lmi.track_from_warm(prob(A, B, x, u, y), w, tc)))(
        *args_of(inst), W1)
    V = jax.vmap
    out["us_per_instance_track_step"] = timeit(jax.jit(V(
        lambda A, B, x, u, y, t: lmi.track_step(prob(A, B, x, u, y), t, tc))), *a2, T1)
    tk = tc._replace(kernel="ffi")
    out["us_per_instance_track_step_kernel"] = timeit(jax.jit(V(
        lambda A, B, x, u, y, t: lmi.track_step(prob(A, B, x, u, y), t, tk))), *a2, T1)

    def point(A, B, x, u, y, t):
        p = prob(A, B, x, u, y)
        st = structure(p)
        data, s, wt = normalise(p)
        groups, _ = affine_blocks(st, data, tc.margin)
        return groups, P.normalised_point(st, p, t.Q, t.Y, t.a, t.X0, s, wt), st, data

    G, v = jax.jit(V(lambda *a: point(*a)[:2]))(*a2, T1)
    S, Z = T1.S, T1.Z
    nu = barrier_parameter(jax.tree_util.tree_map(lambda x: x[0], G))
    ai = structure(prob(*(a[0] for a in a2))).a_index
    u = tc.unroll
    out["us_per_instance_newton"] = timeit(jax.jit(V(
        lambda g, v, S, Z: P.track_newton(g, v, S, Z, nu, ai, tc))), G, v, S, Z)
    out["us_per_instance_inv_factors"] = timeit(jax.jit(V(
        lambda S: P.inverse_factors(S, u))), S)
    out["us_per_instance_schur"] = timeit(jax.jit(V(
        lambda g, S, Z: P.schur(g, [f[0] for f in P.inverse_factors(S, u)[0]], Z))), G, S, Z)
    out["us_per_instance_step_length"] = timeit(jax.jit(V(
        lambda S, Z: P.max_step([f[0] for f in P.inverse_factors(S, u)[0]], Z,
                                   tc.step_frac, tc.bisect, u))), S, Z)
    out["us_per_instance_pivot_cert"] = timeit(jax.jit(V(
        lambda g, v: [P.is_pd(F + tc.margin * jnp.eye(F.shape[-1]), u)
                      for F in evaluate(g, v)])), G, v)
    out["us_per_instance_jacobi_cert"] = timeit(jax.jit(V(
        lambda g, v: [P.min_eig(F, cfg.ipm.jacobi_sweeps) for F in evaluate(g, v)])), G, v)
    try:
        from identifier_cost import measure
        idc = measure(repeats=args.repeats)
        out["identifier_us_per_draw_step"] = idc["new_us_per_draw_step"]
        out["identifier_old_qr_us_per_draw_step"] = idc["old_qr_us_per_draw_step"]
    except Exception as exc:  # noqa: BLE001  (reported, not hidden)
        out["identifier_error"] = repr(exc)
    out["targets"] = {
        "iteration_us": {"target": "<= 15", "value": out["us_per_instance_newton"],
                         "met": bool(out["us_per_instance_newton"] <= 15)},
        "certificate_us": {"target": "<= 5", "value": out["us_per_instance_pivot_cert"],
                           "met": bool(out["us_per_instance_pivot_cert"] <= 5)},
        # issue 19: one tracking channel-step (Newton step, basis, certificate), the
        # engine's default (the kernel on a CPU)
        "track_step_us": {"target": "<= 30", "value": out["us_per_instance_track_step_kernel"],
                          "met": bool(out["us_per_instance_track_step_kernel"] <= 30)}}
    import _machine
    out["machine"] = _machine.info()
    text = json.dumps(out, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")


if __name__ == "__main__":
    main()
