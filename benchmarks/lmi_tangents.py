"""One LMI step's derivative in its state x, three ways, against central differences:
through the solver's iterations, by the implicit function theorem (the engine's
default), and of the tracking target's central point (docs/derivatives.md).

    python benchmarks/lmi_tangents.py --json OUT.json [--step 6]

The instances: the three channels of draw 0 of tests/data/mc_tiny.toml at control step
``--step`` of its flight (the engine's own LMI data there). Per instance, the gain K of

- a converged solve (60 interior-point iterations from the empty warm start), with
  ``tangent="iterations"`` and ``tangent="implicit"``;
- the central point of the tracking target (relative gap 10⁻³: the converged solve,
  then 40 Newton steps of ``lmi.track_step``), with ``tangent="iterations"`` and, from
  that point, one tracking step with ``tangent="implicit"``;

each derivative along one direction dx (x's size), beside central differences of the
same map at h = 1e-3 and 1e-4 (relative to |x|). Reported: the derivatives and the
largest relative difference of each from the differences at 1e-3.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--step", type=int, default=6)
    a = ap.parse_args(argv)
    import jax
    import jax.numpy as jnp
    import numpy as np
    jax.config.update("jax_enable_x64", True)
    from hmc_jax import lmi, study as S
    from hmc_jax.campaign import draws as D
    from hmc_jax.loops import engine, settings

    st = S.load(ROOT / "tests/data/mc_tiny.toml")
    setup = settings.engine_setup(st, resolve="tracking")
    cfg, ctl = setup.config, setup.controls
    batch = D.engine_draws(st, D.sample(st, range(4)), seed=st.campaign.seed)
    carry = jax.vmap(lambda d: engine.init(cfg, ctl, d))(batch)
    stepj = jax.jit(lambda d, c, k: engine.step(cfg, ctl, d, c, k)[0])
    for k in range(a.step):
        carry = stepj(batch, carry, k)
    pre = jax.jit(lambda d, c: jax.vmap(lambda d_, c_: engine._identify_and_compensate(
        cfg, ctl, d_, c_, a.step))(d, c))(batch, carry)
    ipm = cfg.solver.ipm._replace(max_iter=60, cold_iter=60)
    solvers = {t: lmi.JaxConfig(ipm=ipm, tangent=t) for t in ("iterations", "implicit")}
    central = lmi.TrackConfig(iterations=40, gap_target=1e-3, margin=cfg.track.margin,
                              x_floor=cfg.track.x_floor, tangent="iterations")
    one = central._replace(iterations=1, tangent="implicit")
    out = []
    for c, name in enumerate(st.channels):
        A, B, umax, ymax = (v[0, c] for v in (pre.A, pre.B, pre.umax, pre.ymax))
        x0 = pre.x[0, c]
        prob = lambda x: engine._problem(cfg, ctl, A, B, x, umax, ymax)  # noqa: E731
        w0 = lmi.jax_warm_init(prob(x0))
        dx = jnp.array([0.3, -1.0, 0.7]) * jnp.max(jnp.abs(x0))
        fns = {f"converged_{t}": jax.jit(lambda x, cfg_=cfg_: lmi.jax_solve(prob(x), w0, cfg_)[0].K[0])
               for t, cfg_ in solvers.items()}

        def centre(x):
            p = prob(x)
            _, w = lmi.jax_solve(p, w0, solvers["iterations"])
            r, nxt = lmi.track_step(p, lmi.track_from_warm(p, w, central), central)
            return r.K[0], nxt

        centre = jax.jit(centre)
        T0 = centre(x0)[1]
        fns["central_iterations"] = lambda x: centre(x)[0]  # noqa: E731
        fns["central_implicit_one_step"] = jax.jit(
            lambda x: lmi.track_step(prob(x), T0, one)[0].K[0])
        row = {"channel": name, "x": np.asarray(x0).tolist()}
        for key, f in fns.items():
            base = fns["converged_iterations"] if key.startswith("converged") else fns["central_iterations"]
            _, d = jax.jvp(f, (x0,), (dx,))
            fd = {h: np.asarray((base(x0 + h * dx) - base(x0 - h * dx)) / (2 * h)) for h in (1e-3, 1e-4)}
            d = np.asarray(d)
            row[key] = {"jvp": d.tolist(), "fd_1e-3": fd[1e-3].tolist(), "fd_1e-4": fd[1e-4].tolist(),
                        "rel_diff_fd_1e-3": float(np.max(np.abs(d - fd[1e-3])) / np.max(np.abs(fd[1e-3])))}
        out.append(row)
        print(json.dumps(row), flush=True)
    import _machine
    Path(a.json).write_text(json.dumps({"step": a.step, "instances": out,
                                        "machine": _machine.info()}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
