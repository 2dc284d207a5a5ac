"""Cross-validate the JAX LMI backend against the cvxpy + Clarabel backend.

    python benchmarks/crossval_lmi.py --n 1000 --json OUT.json

Instances: the paper's per-channel augmented tracking model (hmc_jax.models.tracking; READING
§4), one vertex, with the case-4 weights and bounds (Wx = 1000 I, Wu = 10, γ = 1e5,
dmax = 1e-4 deg², |δ| ≤ 30° − |uc|, angle and 60 °/s rate rows), the parameters drawn
over the dispersion ranges (f1 ∈ [1.99, 2.01], f2 = 1 − f1 ± 0.01, g per channel) and
closed-loop-like states (‖x‖ log-uniform down to 1e-7, ỹ(k−1) ≈ ỹ(k)); a few percent
are made infeasible (umax tiny with a large state).

For each instance: ``robust_gain(backend="cvxpy")`` (default Clarabel settings, and
``ACCURATE_SOLVER_OPTS`` as a tighter reference for K) and ``robust_gain(
backend="jax")`` batched over all instances (cold), then a warm-started batch on the
next closed-loop state. Reported: the confusion table of statuses, errors of ``a`` and
``K`` where Clarabel certifies (split by Clarabel's own status and by how strongly the
objective determines K), an independent eigenvalue check of every JAX-certified point
(``numpy.linalg.eigvalsh`` on the ``lmi_blocks`` matrices), iterations, timings and
compile times.
"""
from __future__ import annotations

import argparse
import sys
import json
import time
from pathlib import Path

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import hmc_jax  # noqa: F401,E402  (enables float64)
from hmc_jax.models import tracking
from hmc_jax.lmi import (
    ACCURATE_SOLVER_OPTS,
    STATUSES,
    IPMConfig,
    JaxConfig,
    lmi_blocks,
    normalised_problem,
    robust_gain,
    symmetrise,
)
from hmc_jax.lmi.pieces import TRACE_COUNT

DEG = np.pi / 180.0
T = 0.01
CHANNELS = {  # g range, angle limit (deg), command (deg): case 4
    "alpha": ((2.2e-3, 2.6e-3), 10.0, 2.0),
    "beta": ((3.3e-4, 4.6e-4), 5.0, 0.0),
    "phi": ((3.3e-3, 4.2e-3), 30.0, 0.0),
}
WX, WU, GAMMA, DMAX = 1000.0 * np.eye(3), np.array([[10.0]]), 1e5, 1e-4 * DEG**2
BD = np.array([[0.0], [0.0], [1.0]])
C_ROWS = np.asarray(tracking.constraint_rows(T))


def draw(n: int, seed: int = 0, infeasible_frac: float = 0.04) -> dict:
    """``n`` instances as stacked arrays (see the module docstring)."""
    rng = np.random.default_rng(seed)
    names = list(CHANNELS)
    ch = rng.integers(0, 3, n)
    f1 = rng.uniform(1.99, 2.01, n)
    f2 = 1.0 - f1 + rng.uniform(-0.01, 0.01, n)
    g = np.array([rng.uniform(*CHANNELS[names[c]][0]) for c in ch])
    A, B, _ = (np.asarray(m) for m in tracking.augmented_system(f1, f2, g, T))
    uc = rng.uniform(-5.0, 5.0, n) * DEG
    umax = 30.0 * DEG - np.abs(uc)
    ymax = np.stack([np.array([CHANNELS[names[c]][1] - abs(CHANNELS[names[c]][2]), 60.0])
                     for c in ch]) * DEG
    r = 10.0 ** rng.uniform(-7.0, np.log10(0.08), n)  # state size, rad (·s for e)
    y = rng.normal(size=n)
    rate = rng.normal(size=n) * 5.0  # ẏ/ỹ ratio, 1/s
    e = rng.normal(size=n) * 0.5
    x = np.stack([e, y - T * rate * y, y], -1)
    x = x / np.linalg.norm(x, axis=1, keepdims=True) * r[:, None]
    bad = rng.random(n) < infeasible_frac
    x[bad] = x[bad] / np.linalg.norm(x[bad], axis=1, keepdims=True) * rng.uniform(
        0.03, 0.08, bad.sum())[:, None]
    umax[bad] = rng.uniform(1e-4, 3e-3, bad.sum()) * DEG
    return dict(A=A, B=B, x=x, umax=umax, ymax=ymax, channel=np.array(names)[ch],
                forced_infeasible=bad)


def kw_of(inst: dict, i=None) -> dict:
    pick = (lambda a: a) if i is None else (lambda a: a[i])
    return dict(Bd=BD, gamma=GAMMA, dmax=DMAX, umax=pick(inst["umax"]), C=C_ROWS,
                ymax=pick(inst["ymax"]))


def channel_problem(A, B, x, umax, ymax):
    """One instance's LMI problem from its arrays (traceable: ``lmi_cost.py`` and
    ``kernel_lanes.py`` vmap it)."""
    import jax.numpy as jnp

    from hmc_jax.lmi import problem_from_arrays

    kw = kw_of({"umax": umax, "ymax": ymax})
    kw["umax"] = jnp.reshape(kw["umax"], (1,))
    return problem_from_arrays(A[None], B[None], x, WX, WU, **kw)


def instance_args(inst: dict) -> tuple:
    """``(A, B, x, umax, ymax)`` of every instance, as JAX arrays (channel_problem's)."""
    import jax.numpy as jnp

    return tuple(jnp.asarray(inst[k]) for k in ("A", "B", "x", "umax", "ymax"))


def next_state(inst: dict, K: np.ndarray, rng) -> dict:
    """One closed-loop step x⁺ = (A + BK)x + d, uc drifting: the warm-start test."""
    out = dict(inst)
    Acl = inst["A"] + inst["B"] @ np.nan_to_num(K)
    x = np.einsum("bij,bj->bi", Acl, inst["x"])
    x[:, 2] += rng.normal(size=len(x)) * 1e-3 * np.linalg.norm(inst["x"], axis=1)
    out["x"] = x
    out["umax"] = inst["umax"] * (1.0 + rng.uniform(-1e-3, 1e-3, len(x)))
    return out


def numpy_min_eig(inst, i, res_i) -> float:
    """Smallest eigenvalue of every ``lmi_blocks`` matrix at a JAX point (numpy only)."""
    data, s, w = normalised_problem(inst["A"][i], inst["B"][i], inst["x"][i], WX, WU,
                                    **kw_of(inst, i))
    Q, Y, a, X0 = (np.asarray(res_i[k]) for k in ("Q", "Y", "a", "X0"))
    iu = 1.0 / np.atleast_1d(inst["umax"][i])
    Xn = iu[:, None] * X0 * iu[None, :]
    blocks = lmi_blocks(data, Q / s**2, Y / s**2, float(a) / (w * s) ** 2, Xn, np.block)
    eigs = [np.linalg.eigvalsh(symmetrise(M))[0] for M in blocks.values()]
    eigs.append(np.linalg.eigvalsh(symmetrise(Q / s**2))[0])
    return float(min(eigs))


def fixed_gain_cost(inst, i, K) -> float:
    """min a over (Q, a, X) with Y = KQ: the bound a gain K achieves (cvxpy, Clarabel)."""
    data, s, w = normalised_problem(inst["A"][i], inst["B"][i], inst["x"][i], WX, WU,
                                    **kw_of(inst, i))
    Q = cp.Variable((3, 3), symmetric=True)
    a = cp.Variable()
    X = cp.Variable((1, 1), symmetric=True)
    blocks = lmi_blocks(data, Q, np.asarray(K) @ Q, a, X, cp.bmat)
    cons = [symmetrise(M) >> 1e-7 * np.eye(M.shape[0]) for M in blocks.values()]
    prob = cp.Problem(cp.Minimize(a), cons)
    try:
        prob.solve(solver=cp.CLARABEL, **ACCURATE_SOLVER_OPTS)
    except cp.error.SolverError:
        return float("nan")
    return float(a.value * (w * s) ** 2) if a.value is not None else float("nan")


def _cvxpy_gain(*args, **kw):
    """``robust_gain(backend="cvxpy")``, or None when Clarabel panics.

    Clarabel 0.11 can abort with a Rust panic ("Eigval error") that reaches Python as
    ``pyo3_runtime.PanicException``, a ``BaseException`` the cvxpy backend does not
    catch; here it counts as a solver error.
    """
    try:
        return robust_gain(*args, **kw)
    except Exception:
        raise
    except BaseException as exc:  # noqa: B902 - the PanicException
        if type(exc).__name__ != "PanicException":
            raise
        return None


def pct(v) -> dict:
    v = np.asarray(v, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"n": 0}
    q = np.percentile(v, [50, 90, 99, 100])
    return {"n": int(v.size), "p50": q[0], "p90": q[1], "p99": q[2], "max": q[3]}


def rel(a, b):
    return np.abs(a - b) / np.abs(b)


def krel(K, Kref):
    return np.linalg.norm(K - Kref, axis=-1) / np.linalg.norm(Kref, axis=-1)


def confusion(rows, cols) -> dict:
    return {r: {c: int(np.sum((np.asarray(rows) == r) & (np.asarray(cols) == c)))
                for c in STATUSES} for r in STATUSES}


def run(n: int, seed: int, unroll: bool) -> dict:
    inst = draw(n, seed)
    cfg = JaxConfig(ipm=IPMConfig(unroll=unroll))
    out: dict = {"n": n, "seed": seed, "unroll": unroll}

    # --- cvxpy reference (default settings, and tight ones for K)
    cvx = {"status": [], "raw": [], "a": np.full(n, np.nan), "K": np.full((n, 3), np.nan),
           "min_eig": np.full(n, np.nan), "time": np.zeros(n)}
    acc_a, acc_K = np.full(n, np.nan), np.full((n, 3), np.nan)
    panics = 0
    for i in range(n):
        args = (inst["A"][i], inst["B"][i], inst["x"][i], WX, WU)
        t0 = time.perf_counter()
        r = _cvxpy_gain(*args, **kw_of(inst, i))
        cvx["time"][i] = time.perf_counter() - t0
        if r is None:  # Clarabel panicked (a Rust panic that robust_gain does not catch)
            panics += 1
            cvx["status"].append("solver_error")
            cvx["raw"].append("panic")
            continue
        cvx["status"].append(r.status)
        cvx["raw"].append(r.solver_status)
        cvx["a"][i], cvx["K"][i], cvx["min_eig"][i] = r.a, r.K.ravel(), r.min_eig
        ra = _cvxpy_gain(*args, solver_opts=ACCURATE_SOLVER_OPTS, **kw_of(inst, i))
        if ra is None:
            panics += 1
        elif ra.status == "certified":
            acc_a[i], acc_K[i] = ra.a, ra.K.ravel()
    cvx_status = np.array(cvx["status"])

    # --- JAX, batched and cold: compile, then timed
    A, B, x = (jnp.asarray(inst[k]) for k in ("A", "B", "x"))
    t0 = time.perf_counter()
    res = robust_gain(A, B, x, WX, WU, backend="jax", config=cfg, **kw_of(inst))
    jax.block_until_ready(res)
    t_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = robust_gain(A, B, x, WX, WU, backend="jax", config=cfg, **kw_of(inst))
    jax.block_until_ready(res)
    t_cold = time.perf_counter() - t0
    jst = np.array(res.status_name)
    a_j, K_j = np.asarray(res.a), np.asarray(res.K)[:, 0, :]

    # --- independent check of every JAX-certified point
    np_eigs = np.full(n, np.nan)
    for i in np.where(jst == "certified")[0]:
        np_eigs[i] = numpy_min_eig(inst, i, {k: getattr(res, k)[i] for k in ("Q", "Y", "a", "X0")})
    bad_cert = int(np.sum((jst == "certified") & ~(np_eigs > 0)))

    # --- warm start on the next closed-loop state
    rng = np.random.default_rng(seed + 1)
    nxt = next_state(inst, np.asarray(res.K), rng)
    xn = jnp.asarray(nxt["x"])
    t0 = time.perf_counter()
    resw = robust_gain(A, B, xn, WX, WU, backend="jax", config=cfg, warm=res.warm,
                       **kw_of(nxt))
    jax.block_until_ready(resw)
    t_warm_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    resw = robust_gain(A, B, xn, WX, WU, backend="jax", config=cfg, warm=res.warm,
                       **kw_of(nxt))
    jax.block_until_ready(resw)
    t_warm = time.perf_counter() - t0
    resc = robust_gain(A, B, xn, WX, WU, backend="jax", config=cfg, **kw_of(nxt))
    both = (np.asarray(resw.status) == 0) & (np.asarray(resc.status) == 0)

    # --- comparisons where Clarabel certifies
    cert = (cvx_status == "certified") & (jst == "certified")
    raw = np.array(cvx["raw"])
    opt = cert & (raw == "optimal")
    kappa = 1.0 - GAMMA**2 * DMAX / cvx["a"]  # share of a that depends on the state
    ea, eK = rel(a_j, cvx["a"]), krel(K_j, cvx["K"])
    eK_acc = krel(K_j, acc_K)
    ea_acc = rel(a_j, acc_a)
    fail_a = cert & ~(ea <= 1e-4)
    fail_K = cert & ~(eK <= 1e-3)
    # what the failing gains achieve: the bound a with K fixed (ratio to Clarabel's a)
    kcost = {}
    idx = np.where(fail_K)[0][:200]
    if idx.size:
        aj_fixed = np.array([fixed_gain_cost(inst, i, K_j[i:i + 1]) for i in idx])
        ac_fixed = np.array([fixed_gain_cost(inst, i, cvx["K"][i:i + 1]) for i in idx])
        kcost = {"n_checked": int(idx.size),
                 "jax_K_cost_rel_excess": pct((aj_fixed - cvx["a"][idx]) / cvx["a"][idx]),
                 "cvx_K_cost_rel_excess": pct((ac_fixed - cvx["a"][idx]) / cvx["a"][idx])}

    strata = {}
    for lo, hi in ((0.1, 1.01), (1e-2, 0.1), (1e-4, 1e-2), (-1.0, 1e-4)):
        m = opt & (kappa >= lo) & (kappa < hi)
        strata[f"kappa in [{lo:g}, {hi:g})"] = {
            "n": int(m.sum()), "K_rel_err_vs_default": pct(eK[m]),
            "K_rel_err_vs_accurate": pct(eK_acc[m]),
            "K_fail_1e-3_vs_default": int(np.sum(m & ~(eK <= 1e-3))),
            "K_fail_1e-3_vs_accurate": int(np.sum(m & ~(eK_acc <= 1e-3)))}

    it_c, it_w = np.asarray(res.iterations), np.asarray(resw.iterations)
    out.update({
        "confusion_cvxpy_rows_jax_cols": confusion(cvx_status, jst),
        "forced_infeasible": int(inst["forced_infeasible"].sum()),
        "clarabel_panics_(default_or_accurate)": panics,
        "jax_certified_failing_numpy_eig_check": bad_cert,
        "numpy_min_eig_of_jax_certified": pct(np_eigs[jst == "certified"]),
        "both_certified": int(cert.sum()),
        "clarabel_optimal_(not_inaccurate)": int(opt.sum()),
        "a_rel_err": pct(ea[cert]), "a_rel_err_clarabel_optimal": pct(ea[opt]),
        "a_rel_err_vs_accurate": pct(ea_acc[cert]),
        "a_fail_1e-4": int(fail_a.sum()), "a_fail_1e-4_clarabel_optimal": int((fail_a & opt).sum()),
        "a_fail_cases_clarabel_min_eig_below_margin": int(np.sum(fail_a & (cvx["min_eig"] < 1e-7))),
        "K_rel_err": pct(eK[cert]), "K_rel_err_clarabel_optimal": pct(eK[opt]),
        "K_rel_err_vs_accurate": pct(eK_acc[cert]),
        "K_fail_1e-3": int(fail_K.sum()), "K_fail_1e-3_vs_accurate": int(np.sum(cert & ~(eK_acc <= 1e-3))),
        "K_by_kappa_(clarabel_optimal)": strata, "K_failures_fixed_gain_cost": kcost,
        "iterations_cold": pct(it_c) | {"mean": float(it_c.mean())},
        "iterations_warm": pct(it_w) | {"mean": float(it_w.mean())},
        "iterations_warm_where_both_certified": pct(it_w[both]) | {"mean": float(it_w[both].mean())},
        "iterations_cold_where_certified": pct(it_c[jst == "certified"]),
        "warm_vs_cold_same_problem": {"a_rel_diff": pct(rel(np.asarray(resw.a)[both], np.asarray(resc.a)[both])),
                                      "K_rel_diff": pct(krel(np.asarray(resw.K)[both, 0], np.asarray(resc.K)[both, 0])),
                                      "status_agree": int(np.sum(np.asarray(resw.status) == np.asarray(resc.status)))},
        "time_cvxpy_per_instance_s": pct(cvx["time"]) | {"mean": float(cvx["time"].mean())},
        "time_jax_batched_cold_per_instance_s": t_cold / n,
        "time_jax_batched_warm_per_instance_s": t_warm / n,
        "time_jax_first_call_s (compile + solve)": t_first,
        "time_jax_compile_s (first - second call)": t_first - t_cold,
        "time_jax_warm_first_call_s": t_warm_first,
        "jax_traces": dict(TRACE_COUNT),
    })
    # --- the verdict (the criteria of issue 3, K restated where K is determined)
    # Clarabel's "uncertified" (its point fails the eigenvalue check) and "solver_error"
    # decide nothing: they are counted in the confusion table, not compared
    det = opt & (kappa >= 1e-2)
    # where the accurate re-solve did not certify (it happens: one determined instance
    # of 1,000 on an AVX2 machine, whose Clarabel took another path), the reference is
    # the default Clarabel solution, which is certified and optimal there; counted
    no_acc = det & np.isnan(eK_acc)
    eK_det = np.where(no_acc, eK, eK_acc)
    cs = np.asarray(cvx_status)
    checks = {
        "no_jax_certified_point_fails_numpy_eig": bad_cert == 0,
        "jax_certifies_where_clarabel_certifies": bool(np.all(jst[cs == "certified"] == "certified")),
        "jax_infeasible_where_clarabel_infeasible":
            bool(np.all(jst[cs == "infeasible"] == "infeasible")),
        "a_within_1e-4_where_clarabel_optimal": bool(np.all(ea[opt] <= 1e-4)),
        "K_within_1e-3_vs_accurate_where_determined_(kappa>=1e-2)":
            bool(np.all(eK_det[det] <= 1e-3)),
    }
    out["verdict"] = {"checks": checks, "n_K_determined": int(det.sum()),
                      "n_K_determined_without_accurate_reference (compared with the default "
                      "Clarabel solution)": int(no_acc.sum()),
                      "K_rel_err_vs_default_where_no_accurate_reference":
                          [float(x) for x in eK[no_acc]],
                      "n_K_not_determined_(kappa<1e-2)": int((opt & ~(kappa >= 1e-2)).sum()),
                      "passed": bool(all(checks.values()))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    ap.add_argument("--no-unroll", action="store_true",
                    help="IPMConfig(unroll=False): faster compile, slower solve")
    args = ap.parse_args()
    out = run(args.n, args.seed, unroll=not args.no_unroll)
    import _machine
    out["machine"] = _machine.info()
    text = json.dumps(out, indent=2, default=float)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    if not out["verdict"]["passed"]:
        failed = [k for k, v in out["verdict"]["checks"].items() if not v]
        print(f"cross-validation FAILED: {', '.join(failed)}", file=sys.stderr)
        sys.exit(1)
    print("cross-validation passed", file=sys.stderr)


if __name__ == "__main__":
    main()
