"""Fidelity and cost of ``lmi.resolve = "tracking"`` against the converged ``every_step``.

    python benchmarks/tracking_fidelity.py --json OUT.json [--draws 64] [--steps 2000]
        [--iterations 1,2,3,4] [--studies studies/mc/aero_uniform.toml,
         studies/mc/ablation_ago.toml] [--a-every 10] [--with-cached]

For each study (its first D draws, its horizon or --steps) and each
``iterations_per_step``, on the same draws in one process:

* ``fallback_share``: channel-steps that kept an older certified gain; ``resolve_share``:
  channel-steps re-solved to convergence (the iterate not certified or off the path);
  ``uncertified_applied``: steps whose applied gain was never certified (must be 0);
* ``a_ratio``: ``a_tracking / a_converged`` at the *same* state and data — every
  ``--a-every``-th step where the tracking iterate's gain was applied, the recorded
  step's problem (x, θ̂, umax) solved to convergence by the JAX backend (cold, 60
  iterations); median, p99 and max over those channel-steps;
* ``a_increase_share``: steps where a channel's applied ``a`` rose from the previous
  step (the stability argument of Theorem 2 uses its decrease; reported, not assumed);
* the largest difference along the trajectories (angles, commanded deflections, rates,
  every step) and per-draw metric differences against ``every_step`` (largest
  absolute), both over the draws that pass in both runs (a diverging draw differs
  without bound), pass/fail
  agreement per requirement and draw, and the paired tests of ``hmc-jax compare``
  (McNemar exact on each requirement, Wilcoxon on each metric);
* draw-steps per second of both runs (one run of the compiled program; compile timed apart);
* with ``--with-cached``, the same comparison for ``resolve = "cached"`` on the same draws.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hmc_jax import study  # noqa: E402
from hmc_jax.campaign import draws as dispersions  # noqa: E402
from hmc_jax.loops import engine, settings as assemble  # noqa: E402
from hmc_jax.models import tracking  # noqa: E402
from hmc_jax.analysis.statistics import requirement_flags  # noqa: E402
from hmc_jax import lmi  # noqa: E402
from hmc_jax.campaign.records import outcome_rows  # noqa: E402

METRICS = ["alpha_err_deg", "phi_err_deg", "beta_max_deg", "max_abs_de_deg",
           "max_abs_da_deg", "max_abs_dr_deg", "max_abs_wx_deg_s", "max_abs_wy_deg_s",
           "max_abs_wz_deg_s"]
CONVERGED = lmi.JaxConfig(ipm=lmi.IPMConfig(max_iter=60, unroll=True))


def _run(st, batch, resolve):
    """Compile ahead of time (timed apart), then one timed run of the compiled program."""
    cfg = assemble.engine_config(st, resolve=resolve, record=True)
    ctl = assemble.controls(st)
    t0 = time.perf_counter()
    program = engine.run_jit.lower(cfg, ctl, batch).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = program(ctl, batch)
    jax.block_until_ready(out.metrics)
    run_s = time.perf_counter() - t0
    return jax.tree_util.tree_map(np.asarray, out), run_s, compile_s, cfg, ctl


def _a_ratio(out, cfg, ctl, batch, every: int):
    """``a_tracking / a_converged`` on every ``every``-th step where the iterate's gain
    was applied (certified, not re-solved)."""
    rec = out.trajectory
    use = rec["certified"] & ~rec["resolved"]
    use[np.arange(use.shape[0]) % every != 0] = False
    k, d, c = np.nonzero(use)
    if len(k) == 0:
        return None
    theta = rec["theta"][k, d, c]
    A, B, _ = tracking.augmented_system(theta[:, 0], theta[:, 1], theta[:, 2], cfg.dt)
    cmd = np.asarray(batch.command)[d, np.asarray(engine._idx(cfg))[c]]
    ymax = np.asarray(jax.vmap(tracking.constraint_bounds)(
        np.asarray(ctl.angle_max)[c], np.asarray(ctl.rate_max)[c], cmd))
    solve = jax.jit(jax.vmap(lambda A_, B_, x_, u_, y_, w_: lmi.jax_solve(
        engine._problem(cfg, ctl, A_, B_, x_, u_, y_), w_, CONVERGED)[0]))
    w0 = lmi.jax_warm_init(engine._problem(cfg, ctl, jnp.asarray(A[0]), jnp.asarray(B[0]),
                                       jnp.asarray(rec["x"][k[0], d[0], c[0]]),
                                       jnp.asarray(rec["umax"][k[0], d[0], c[0]]),
                                       jnp.asarray(ymax[0])))
    W = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (len(k),) + v.shape), w0)
    res = solve(jnp.asarray(A), jnp.asarray(B), jnp.asarray(rec["x"][k, d, c]),
                jnp.asarray(rec["umax"][k, d, c]), jnp.asarray(ymax), W)
    ok = np.asarray(res.status) == lmi.CERTIFIED_CODE
    r = rec["a"][k, d, c][ok] / np.asarray(res.a)[ok]
    return {"n": int(ok.sum()), "median": float(np.median(r)),
            "p99": float(np.percentile(r, 99)), "max": float(r.max()), "min": float(r.min())}


def _a_increase_share(out):
    a = out.trajectory["a"]  # (steps, D, C), NaN where no fresh certificate
    up = (a[1:] > a[:-1] * (1 + 1e-12)) & np.isfinite(a[1:]) & np.isfinite(a[:-1])
    both = np.isfinite(a[1:]) & np.isfinite(a[:-1])
    return float(up.sum() / max(1, both.sum()))


def _paired_tests(rows_t, rows_e, st, both=None):
    """Requirements on every draw; metric differences on the draws ``both`` (default all)."""
    ft, fe = requirement_flags(rows_t, st), requirement_flags(rows_e, st)
    reqs = {}
    for name in ft.columns:
        x, y = ft[name].to_numpy(), fe[name].to_numpy()
        b, c = int((x & ~y).sum()), int((~x & y).sum())
        p = float(stats.binomtest(b, b + c, 0.5).pvalue) if b + c else 1.0
        reqs[name] = {"agree": int((x == y).sum()), "of": len(x), "mcnemar_p": p}
    mets = {}
    for m in METRICS:
        x, y = rows_t[m].to_numpy(float), rows_e[m].to_numpy(float)
        ok = np.isfinite(x) & np.isfinite(y) & (True if both is None else both)
        p = float(stats.wilcoxon(x[ok], y[ok]).pvalue) if np.any(x[ok] != y[ok]) else 1.0
        mets[m] = {"max_abs_diff": float(np.max(np.abs(x[ok] - y[ok]))) if ok.any() else None,
                   "wilcoxon_p": p}
    return reqs, mets


def _against(run, ref, st, D, n):
    """What a run (``tracking`` or ``cached``) changes against ``every_step``."""
    out, run_s, compile_s, cfg, ctl = run
    ref_out, ref_s, rows_e = ref
    C = len(st.channels)
    rows = outcome_rows(out, st, np.arange(D))
    # A draw that fails in either run (a divergence, most often) has metrics and a
    # trajectory that differ without bound once it leaves the envelope: the differences
    # below are over the draws that pass in both; the pass/fail agreement is over all.
    both = rows["passed"].to_numpy(bool) & rows_e["passed"].to_numpy(bool)
    reqs, mets = _paired_tests(rows, rows_e, st, both)
    traj_diff = lambda key: float(np.degrees(np.abs(  # noqa: E731
        out.trajectory[key] - ref_out.trajectory[key]))[:, both].max()) if both.any() else None
    return {
        "draws_passing_in_both": int(both.sum()),
        "draw_steps_per_s": D * n / run_s, "compile_s": compile_s,
        "speedup_vs_every_step": ref_s / run_s,
        "fallback_share": float(out.metrics.fallback.sum() / (D * n * C)),
        "resolve_share": float(out.metrics.resolves.sum() / (D * n * C)),
        "uncertified_applied": int(out.metrics.uncertified_applied.sum()),
        "failed_draws": int((~rows["passed"].astype(bool)).sum()),
        "a_increase_share": _a_increase_share(out),
        # along the whole trajectory, every step of every draw passing in both
        "max_abs_angle_diff_deg": traj_diff("angles"),
        "max_abs_delta_cmd_diff_deg": traj_diff("delta_cmd"),
        "max_abs_rate_diff_deg_s": traj_diff("rates"),
        "same_pass_fail": bool(all(r["agree"] == r["of"] for r in reqs.values())),
        "requirements": reqs, "metrics": mets,
    }


def _brief(path, label, d):
    print(json.dumps({"study": path, "run": label,
                      **{k: v for k, v in d.items() if k not in ("requirements", "metrics")}}),
          flush=True)


def one_study(path, D, steps, iterations, a_every, with_cached=False):
    st = study.load(path)
    if steps:
        dur = steps * st.sim.dt_s
        st = dataclasses.replace(st, sim=dataclasses.replace(
            st.sim, duration_s=dur, settle_s=min(st.sim.settle_s, dur / 2)))
    n = st.n_steps
    table = dispersions.sample(st, range(D), seed=st.campaign.seed,
                               total=max(D, st.campaign.draws))
    batch = dispersions.engine_draws(st, table, st.campaign.seed)
    ref, ref_s, ref_c, _, _ = _run(st, batch, "every_step")
    rows_e = outcome_rows(ref, st, np.arange(D))
    out = {"study": str(path), "draws": D, "steps": n,
           "draw_steps_per_s_every_step": D * n / ref_s,
           "compile_s_every_step": ref_c,
           "failed_draws_every_step": int((~rows_e["passed"].astype(bool)).sum()),
           "uncertified_applied_every_step": int(ref.metrics.uncertified_applied.sum()),
           "by_iterations": {}}
    for it in iterations:
        sti = dataclasses.replace(st, lmi=dataclasses.replace(st.lmi, iterations_per_step=it))
        run = _run(sti, batch, "tracking")
        d = _against(run, (ref, ref_s, rows_e), sti, D, n)
        tr, _, _, cfg, ctl = run
        d["a_ratio"] = _a_ratio(tr, cfg, ctl, batch, a_every)
        d["a_increase_share_every_step"] = _a_increase_share(ref)
        out["by_iterations"][str(it)] = d
        _brief(path, f"tracking, iterations {it}", d)
    if with_cached:  # the other fast mode, on the same draws (an older certified gain kept)
        out["cached"] = _against(_run(st, batch, "cached"), (ref, ref_s, rows_e), st, D, n)
        _brief(path, "cached", out["cached"])
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--draws", type=int, default=64)
    ap.add_argument("--steps", type=int, default=0, help="0: the study's horizon")
    ap.add_argument("--iterations", default="1,2,3,4")
    ap.add_argument("--studies", default="studies/mc/aero_uniform.toml,"
                                         "studies/mc/ablation_ago.toml")
    ap.add_argument("--a-every", type=int, default=10)
    ap.add_argument("--with-cached", action="store_true",
                    help="also run resolve = 'cached' on the same draws")
    args = ap.parse_args(argv)
    its = [int(v) for v in args.iterations.split(",")]
    import _machine
    res = {"device": str(jax.devices()[0]), "machine": _machine.info(), "studies": []}
    for p in args.studies.split(","):
        path = p if Path(p).is_absolute() else str(ROOT / p)
        res["studies"].append(one_study(path, args.draws, args.steps, its, args.a_every,
                                           args.with_cached))
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
