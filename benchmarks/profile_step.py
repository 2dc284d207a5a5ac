"""Where one scan step of the engine spends its time: compiled size and timed pieces.

    python benchmarks/profile_step.py [--draws 250] [--warmup 300] [--reps 20]
        [--modes every_step,cached,tracking] [--trace] [--no-pieces] [--json OUT.json]

For each ``lmi.resolve`` mode, ``engine.step`` (one 0.01 s control period of a batch of
``--draws`` draws of ``studies/mc/aero_uniform.toml``, the campaign's chunk size) is
jitted alone and

* its compiled program described: compile time (``lower(...).compile()``), the number
  of HLO instructions and of fusions in the optimised module's text, and XLA's own cost
  analysis (flops, bytes accessed);
* advanced ``--warmup`` steps from the initial carry (past the identification window
  and the opening transient, where ``tracking`` re-solves), then timed over ``--reps``
  further steps (best of three passes), per draw-step and per channel-step.

For ``tracking``, the pieces of that steady-state step are then timed as separate
jitted, vmapped functions on the same data (each the best of ``--reps``; µs per
channel instance, ``D × 3`` instances): ``identify`` (identification, compensation and
the LMI data of every draw), ``track`` (the path-following step of every channel,
``lmi.track_step``), ``restart`` (a converged solve plus ``track_from_warm`` for every
channel: what a re-solve costs per instance), ``advance`` (gains applied, plant and
windows stepped, metrics), and inside ``track``: ``normalise`` (the scalings),
``basis`` (+ the affine basis of every LMI), ``newton`` (one fixed-gap HKM Newton step
on the carried iterate), with its parts ``factors`` (Cholesky and inverse of every S
and Z block), ``schur`` (the Schur complement ``M``), ``solve`` (factor ``M`` and
solve with refinement), ``step_length`` (both step-length searches), and ``cert``
(the pivot certificate at the new point and the gain ``K``).
``--trace`` (recommended: it is what found the costs of docs/engine.md) also records a
JAX profiler trace of ``--reps`` steady-state steps of each mode and reports, per
instance, the time of the top XLA thunks (fusions, dots, loops) with the JAX source
scope each came from (the ``op_name`` metadata of the compiled HLO), and the body size
of each top fusion (a fusion of hundreds of instructions that writes an (n, k, k) array
recomputes its producers for every element). Separately jitted pieces are a rough
guide only: XLA fuses and lays out a piece alone differently than inside the step
(measured: the pieces summed to more than the whole step).
Wall times on a shared 2-core CPU are noisy (±30 % between identical runs): compare
numbers of one run only.
"""
from __future__ import annotations

import argparse
import json
import platform
import re
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hmc_jax import lmi, study  # noqa: E402
from hmc_jax.campaign import draws as dispersions  # noqa: E402
from hmc_jax.lmi import _jax_ipm as ipm  # noqa: E402
from hmc_jax.lmi import _jax_track as trk  # noqa: E402
from hmc_jax.lmi._jax_linalg import cholesky, is_pd, spd_solve, tril_inverse  # noqa: E402
from hmc_jax.lmi._jax_problem import (affine_blocks, barrier_parameter, evaluate,  # noqa: E402
                                      normalise, structure, unpack)
from hmc_jax.lmi._jax_api import _normalised_point  # noqa: E402
from hmc_jax.loops import engine, settings as assemble  # noqa: E402


def hlo_stats(compiled) -> dict:
    """Instruction and fusion counts of an optimised HLO module, and XLA's cost analysis."""
    text = compiled.as_text()
    lines = [ln.strip() for ln in text.splitlines()]
    instr = [ln for ln in lines if re.match(r"^(ROOT )?%?[\w.\-]+ = ", ln)]
    fusions = sum(1 for ln in instr if re.search(r"= \S+ fusion\(", ln))
    comps = sum(1 for ln in lines if re.match(r"^(ENTRY )?%?[\w.\-]+ .*\{$", ln))
    ops: dict[str, int] = {}
    for ln in instr:
        m = re.search(r"= \S+ ([a-z\-]+)\(", ln)
        if m:
            ops[m.group(1)] = ops.get(m.group(1), 0) + 1
    out = {"hlo_instructions": len(instr), "hlo_fusions": fusions, "hlo_computations": comps,
           "hlo_top_ops": dict(sorted(ops.items(), key=lambda kv: -kv[1])[:12])}
    try:
        ca = compiled.cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        out["flops"] = float(ca.get("flops", float("nan")))
        out["bytes_accessed"] = float(ca.get("bytes accessed", float("nan")))
    except Exception:  # noqa: BLE001 - not every backend reports a cost analysis
        pass
    return out


def fusion_sizes(text: str) -> dict:
    """Instructions in the body of each fusion of an optimised HLO module, by name."""
    bodies = {}
    for m in re.finditer(r"\n%?([\w.\-]+) [^\n]*\{\n(.*?)\n\}", text, re.S):
        bodies[m.group(1)] = m.group(2).count("\n") + 1
    out = {}
    for ln in text.splitlines():
        m = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = .*? fusion\(.*calls=%?([\w.\-]+)", ln)
        if m:
            out[m.group(1)] = bodies.get(m.group(2), 0)
    return out


def op_scopes(text: str) -> dict:
    """The JAX scope (``op_name`` metadata) of each instruction of an HLO module."""
    out = {}
    for ln in text.splitlines():
        m = re.match(r'\s*(?:ROOT )?%?([\w.\-]+) = .*?op_name="([^"]*)"', ln)
        if m:
            out[m.group(1)] = m.group(2)
    return out


def trace_thunks(compiled, args, *, reps: int, instances: int, top: int = 15,
                 folder: str | None = None) -> dict:
    """Per-instance time of the top thunks of ``compiled`` over ``reps`` calls (a JAX
    profiler trace), with each thunk's scope and, for fusions, its body size."""
    import collections
    import glob
    import tempfile
    text = compiled.as_text()
    scopes, sizes = op_scopes(text), fusion_sizes(text)
    folder = folder or tempfile.mkdtemp(prefix="hmc-trace-")
    jax.block_until_ready(compiled(*args))
    jax.profiler.start_trace(folder)
    for _ in range(reps):
        jax.block_until_ready(compiled(*args))
    jax.profiler.stop_trace()
    path = sorted(glob.glob(f"{folder}/**/*.xplane.pb", recursive=True))[-1]
    data = jax.profiler.ProfileData.from_file(path)
    tot = collections.Counter()
    for plane in data.planes:
        for line in plane.lines:
            for ev in line.events:
                if ev.name in scopes or ev.name in sizes:
                    tot[ev.name] += ev.duration_ns
    scale = 1e-3 / (reps * instances)  # ns over all calls -> us per instance and call
    rows = [{"thunk": name, "us": d * scale, "fusion_body": sizes.get(name),
             "scope": "/".join(scopes.get(name, "").split("/")[1:])[-120:]}
            for name, d in tot.most_common(top)]
    # a while thunk's time includes the thunks of its body, which are events of their
    # own: the total leaves the loops out so that nothing is counted twice
    flat = sum(d for name, d in tot.items() if not re.match(r"while(\.|$)", name))
    return {"thunks_total_us": flat * scale, "top_thunks": rows,
            "note": "a while row includes its body's rows; the total counts no while row"}


def best_time(f, *args, reps: int) -> float:
    """Best wall time of ``reps`` calls of an already-compiled ``f`` (seconds)."""
    jax.block_until_ready(f(*args))
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t)
    return best


def profile_mode(st, batch, resolve: str, args) -> tuple[dict, object]:
    cfg = assemble.engine_config(st, resolve=resolve, theta_tol=st.lmi.theta_tol)
    ctl = assemble.controls(st)
    carry = jax.jit(jax.vmap(lambda d: engine.init(cfg, ctl, d)))(batch)
    step = jax.jit(lambda c, k: engine.step(cfg, ctl, batch, c, k)[0])
    t0 = time.perf_counter()
    lowered = step.lower(carry, jnp.asarray(0))
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    res = {"trace_lower_s": t1 - t0, "compile_s": t2 - t1, **hlo_stats(compiled)}
    for k in range(args.warmup):
        carry = compiled(carry, jnp.asarray(k))
    jax.block_until_ready(carry)
    k0 = args.warmup
    best = float("inf")
    for _ in range(3):
        c = carry
        t = time.perf_counter()
        for k in range(k0, k0 + args.reps):
            c = compiled(c, jnp.asarray(k))
        jax.block_until_ready(c)
        best = min(best, (time.perf_counter() - t) / args.reps)
    D, C = args.draws, len(cfg.channels)
    res["step_us_per_draw"] = best / D * 1e6
    res["step_us_per_channel"] = best / (D * C) * 1e6
    if args.trace:
        res["trace_us_per_channel"] = trace_thunks(
            compiled, (carry, jnp.asarray(k0)), reps=args.reps, instances=D * C)
    return res, (cfg, ctl, carry)


def tracking_pieces(batch, cfg, ctl, carry, k, args) -> dict:
    """The steady-state tracking step's pieces on the same data (µs per channel)."""
    D = args.draws
    n_inst = D * len(cfg.channels)
    us = lambda s: s / n_inst * 1e6  # noqa: E731
    reps = args.reps
    kk = jnp.asarray(k)
    ident = jax.jit(jax.vmap(lambda d, c: engine._identify_and_compensate(cfg, ctl, d, c, kk)))
    pre = ident(batch, carry)
    out = {"identify": us(best_time(ident, batch, carry, reps=reps))}
    flat = lambda t: t.reshape((n_inst,) + t.shape[2:])  # noqa: E731
    P = (flat(pre.A), flat(pre.B), flat(pre.x), flat(pre.umax), flat(pre.ymax))
    state = jax.tree_util.tree_map(flat, carry.controller.track)
    warm = jax.tree_util.tree_map(flat, carry.controller.warm)
    tc = cfg.track
    prob = lambda A, B, x, u, y: engine._problem(cfg, ctl, A, B, x, u, y)  # noqa: E731

    track = jax.jit(jax.vmap(lambda A, B, x, u, y, s: lmi.track_step(prob(A, B, x, u, y), s, tc)))
    out["track"] = us(best_time(track, *P, state, reps=reps))

    def restart(A, B, x, u, y, w):
        sol = engine._solve_one(cfg, ctl, A, B, x, u, y, w)
        return lmi.track_from_warm(prob(A, B, x, u, y), sol.warm, tc)
    out["restart"] = us(best_time(jax.jit(jax.vmap(restart)), *P, warm, reps=max(3, reps // 4)))

    sol = jax.jit(lambda p, c: engine._track_batch(cfg, ctl, p, c))(pre, carry.controller)
    adv = jax.jit(jax.vmap(lambda d, c, p, s: engine._apply_and_advance(cfg, ctl, d, c, p, s, kk)[0]))
    out["advance"] = us(best_time(adv, batch, carry, pre, sol, reps=reps))

    # --- inside track_step
    def setup(A, B, x, u, y, s):
        p = prob(A, B, x, u, y)
        stc = structure(p)
        data, sc, w = normalise(p, tc.x_floor)
        return p, stc, data, sc, w

    def f_norm(*a):
        _, _, data, sc, w = setup(*a)
        return data, sc, w

    def f_basis(*a):
        _, stc, data, _, _ = setup(*a)
        return affine_blocks(stc, data, tc.margin)[0]

    def start(*a):
        p, stc, data, sc, w = setup(*a)
        s = a[-1]
        groups, _ = affine_blocks(stc, data, tc.margin)
        v = _normalised_point(stc, p, s.Q, s.Y, s.a, s.X0, sc, w)
        S, Z = trk._rescaled(groups, s.S, s.Z, s.s / sc)
        return groups, v, S, Z, stc

    def f_newton(*a):
        groups, v, S, Z, stc = start(*a)
        return trk._newton(groups, v, S, Z, barrier_parameter(groups), stc.a_index, tc)

    def f_factors(*a):
        groups, v, S, Z, stc = start(*a)
        fac, _ = ipm._inv_factors(S, tc.unroll)
        LiZ = [tril_inverse(cholesky(Zi, tc.unroll)[0], tc.unroll) for Zi in Z]
        return fac, LiZ

    def f_schur(*a):
        groups, v, S, Z, stc = start(*a)
        fac, _ = ipm._inv_factors(S, tc.unroll)
        return ipm._schur(groups, [f[0] for f in fac], Z)

    def f_solve(*a):
        groups, v, S, Z, stc = start(*a)
        fac, _ = ipm._inv_factors(S, tc.unroll)
        solve, ok = ipm._chol_solver(ipm._schur(groups, [f[0] for f in fac], Z), tc.unroll)
        return solve(jnp.ones(v.shape[0])), ok

    def f_steps(*a):
        groups, v, S, Z, stc = start(*a)
        fac, _ = ipm._inv_factors(S, tc.unroll)
        LiZ = [tril_inverse(cholesky(Zi, tc.unroll)[0], tc.unroll) for Zi in Z]
        return (ipm._max_step([f[0] for f in fac], Z, tc.step_frac, tc.bisect, tc.unroll),
                ipm._max_step(LiZ, S, tc.step_frac, tc.bisect, tc.unroll))

    def f_cert(*a):
        groups, v, S, Z, stc = start(*a)
        ok = True
        for Fi in evaluate(groups, v):
            ok = ok & jnp.all(is_pd(Fi + tc.margin * jnp.eye(Fi.shape[-1]), tc.unroll))
        Qn, Yn, _, _ = unpack(stc, v)
        return ok, spd_solve(Qn, Yn, tc.unroll)

    for name, f in [("normalise", f_norm), ("basis", f_basis),
                    ("start", lambda *a: start(*a)[:4]), ("newton", f_newton),
                    ("factors", f_factors), ("schur", f_schur), ("solve", f_solve),
                    ("step_length", f_steps), ("cert", f_cert)]:
        out[name] = us(best_time(jax.jit(jax.vmap(f)), *P, state, reps=reps))
    # the pieces after "start" include it: subtract to get their own cost
    for name in ("newton", "factors", "schur", "solve", "step_length", "cert"):
        out[name + "_own"] = out[name] - out["start"]
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", default=str(ROOT / "studies/mc/aero_uniform.toml"))
    ap.add_argument("--draws", type=int, default=250)
    ap.add_argument("--warmup", type=int, default=300)
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--modes", default="every_step,cached,tracking")
    ap.add_argument("--json", default=None)
    ap.add_argument("--trace", action="store_true",
                    help="also attribute the step's time to XLA thunks (profiler trace)")
    ap.add_argument("--no-pieces", action="store_true",
                    help="skip the separately jitted pieces of the tracking step")
    args = ap.parse_args(argv)
    st = study.load(args.study)
    D = args.draws
    table = dispersions.sample(st, range(D), seed=st.campaign.seed,
                               total=max(D, st.campaign.draws))
    batch = dispersions.engine_draws(st, table, st.campaign.seed)
    res = {"study": args.study, "draws": D, "warmup_steps": args.warmup,
           "device": str(jax.devices()[0]), "platform": platform.platform(),
           "jax": jax.__version__}
    import _machine
    res["machine"] = _machine.info()
    for mode in args.modes.split(","):
        r, (cfg, ctl, carry) = profile_mode(st, batch, mode, args)
        res[mode] = r
        print(f"{mode}: compile {r['compile_s']:.1f} s, {r['hlo_instructions']} HLO "
              f"instructions ({r['hlo_fusions']} fusions), "
              f"{r['step_us_per_channel']:.1f} us per channel-step", flush=True)
        if "trace_us_per_channel" in r:
            for row in r["trace_us_per_channel"]["top_thunks"][:6]:
                print(f"    {row['us']:7.2f} us  {row['thunk']} ({row['fusion_body']}) "
                      f"{row['scope'][-70:]}", flush=True)
        if mode == "tracking" and not args.no_pieces:
            res["tracking_pieces_us_per_channel"] = p = tracking_pieces(
                batch, cfg, ctl, carry, args.warmup, args)
            print("  " + ", ".join(f"{k} {v:.1f}" for k, v in p.items()), flush=True)
    text = json.dumps(res, indent=2)
    if args.json:
        Path(args.json).write_text(text + "\n")
    else:
        print(text)


if __name__ == "__main__":
    main()
