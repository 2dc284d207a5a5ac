"""Cost of forward-mode derivatives of every margin against the primal run, same draws,
same process (issue 21's targets: a tangent batch of all dispersed coefficients ≤ 3× a
primal run, its compile ≤ 2× the primal compile), and their NaN count.

    python benchmarks/derivatives.py --json OUT.json [--study studies/mc/aero_uniform.toml]
        [--draws 64] [--duration S] [--repeat 2] [--rule shipped|zero|rhs]
        [--cut identifier] [--save-jacobian J.npy] [--compare J.npy]

For the study's first ``--draws`` draws (one batch): the primal program
(``engine.run_jit``, what a campaign runs) and the derivative program
(:func:`hmc_jax.campaign.gradients.jacobian`: ``vmap`` of ``jvp`` over the d unit
tangents, the primal inside it computed once), each compiled (first call: compile +
run) and run again ``--repeat`` times (the best run kept). ``--duration`` shortens the
flights (the study's ``sim.duration_s``), for a quick look. Reported: seconds of each,
the ratios, NaN entries of the (draws, requirements, coefficients) array and how many
draws are ok.

``--rule`` swaps the LMI step's implicit tangent rule (hmc_jax.lmi._jax_implicit)
before anything is compiled, to see where the derivative's cost goes (each variant is
its own process, with its own primal baseline): ``zero`` returns a zero tangent (the
plant, identifier, compensation and metrics still differentiated; the LMI data's
tangent then unused), ``rhs`` forms the right-hand side's tangent (the LMI data and
the Newton system's right side differentiated) but no Schur complement or solve. The
derivatives of these variants are wrong on purpose; only their cost is of use.

``--cut identifier`` stops the tangent at the gray identifier's input (its window), so
that the identifier's least-squares solve is not differentiated: with ``--rule zero``
what remains is the plant, the compensation, the tracking state and the metrics. Wrong
on purpose too; the difference to ``--rule zero`` alone is the identifier's share.

``--save-jacobian`` keeps the (draws, requirements, coefficients) array; ``--compare``
reads one (another commit's, the same draws) and reports the largest and median
relative difference of the entries both have finite and above 1e-12 of the largest
(issue 30's "derivative values unchanged to 1e-8"). Every result records the CPU (model
and vector instruction set) and the LMI kernel path (benchmarks/_machine.py).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--study", default=str(ROOT / "studies/mc/aero_uniform.toml"))
    ap.add_argument("--draws", type=int, default=64)
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--rule", choices=("shipped", "zero", "rhs"), default="shipped")
    ap.add_argument("--cut", choices=("identifier",), default=None)
    ap.add_argument("--save-jacobian", default=None)
    ap.add_argument("--compare", default=None)
    a = ap.parse_args(argv)

    import jax
    import numpy as np
    jax.config.update("jax_enable_x64", True)
    from hmc_jax import study as S
    from hmc_jax.campaign import draws as D, gradients as G
    import _machine
    from hmc_jax.loops import engine, settings

    if a.rule != "shipped":
        _swap_rule(a.rule)
    if a.cut == "identifier":
        _cut_identifier()
    st = S.load(a.study)
    if a.duration is not None:
        st = dataclasses.replace(st, sim=dataclasses.replace(st.sim, duration_s=a.duration))
    setup = settings.engine_setup(st)
    names = G.check_differentiable(st)
    table = D.sample(st, range(a.draws))
    batch = D.engine_draws(st, table, seed=st.campaign.seed)
    vals = table[list(names)].to_numpy(float)

    def timed(f):
        t0 = time.perf_counter()
        r = f()
        jax.block_until_ready(jax.tree_util.tree_leaves(r))
        return time.perf_counter() - t0, r

    primal = lambda: engine.run_jit(setup.config, setup.controls, batch)  # noqa: E731
    deriv = lambda: G.jacobian(st, setup, batch, vals, names)  # noqa: E731
    p_first, _ = timed(primal)
    p_run = min(timed(primal)[0] for _ in range(a.repeat))
    d_first, (out, J) = timed(deriv)
    d_run = min(timed(deriv)[0] for _ in range(a.repeat))
    ok = int(np.sum(np.asarray(out.status) == engine.DRAW_OK))
    res = {"study": a.study, "rule": a.rule, "cut": a.cut, "draws": a.draws, "duration_s": st.sim.duration_s,
           "resolve": st.lmi.resolve, "coefficients": list(names),
           "requirements": int(J.shape[1]),
           "primal": {"first_call_s": p_first, "run_s": p_run,
                      "compile_s": p_first - p_run},
           "derivatives": {"first_call_s": d_first, "run_s": d_run,
                           "compile_s": d_first - d_run},
           "run_ratio": d_run / p_run, "compile_ratio": (d_first - d_run) / (p_first - p_run),
           "nan_entries": int(np.isnan(J[np.asarray(out.status) == engine.DRAW_OK]).sum()),
           "entries": int(J[np.asarray(out.status) == engine.DRAW_OK].size), "ok_draws": ok,
           "machine": _machine.info()}
    if a.save_jacobian:
        np.save(a.save_jacobian, J)
    if a.compare:
        ref = np.load(a.compare)
        both = np.isfinite(ref) & np.isfinite(J)
        big = both & (np.abs(ref) > 1e-12 * np.nanmax(np.abs(ref)))
        rel = np.abs(J[big] - ref[big]) / np.abs(ref[big])
        res["against"] = {"file": a.compare, "entries": int(big.sum()),
                          "finite_pattern_equal": bool(np.array_equal(np.isfinite(ref),
                                                                      np.isfinite(J))),
                          "max_rel": float(rel.max()), "median_rel": float(np.median(rel))}
    Path(a.json).write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))
    return 0


def _cut_identifier() -> None:
    """The identifier's window enters with a zero tangent (module docstring, ``--cut``)."""
    import jax
    from hmc_jax.models import gray_id
    orig = gray_id.identify_window
    gray_id.identify_window = lambda w, *a, **k: orig(jax.lax.stop_gradient(w), *a, **k)


def _swap_rule(rule: str) -> None:
    """Replace the implicit rule's JVP (module docstring, ``--rule``)."""
    import jax
    import jax.numpy as jnp
    from hmc_jax.lmi import _jax_implicit as I

    def zero(st, margin, a_index, unroll, rel, primals, tangents):
        return primals[1], jnp.zeros_like(primals[1])

    def rhs(st, margin, a_index, unroll, rel, primals, tangents):
        data, v, S_, Z_ = primals
        v, S_, Z_ = jax.lax.stop_gradient((v, S_, Z_))
        Sinv = [f[1] for f in I.ipm._inv_factors(S_, unroll)[0]]  # as the shipped rule

        def rhs_of(d):
            g, _ = I.affine_blocks(st, d, margin)
            return I._rhs(g, v, S_, Z_, Sinv, 1.0, a_index)

        return v, jax.jvp(rhs_of, (data,), (tangents[0],))[1]

    I.implicit_point.defjvp({"zero": zero, "rhs": rhs}[rule])


if __name__ == "__main__":
    sys.exit(main())
