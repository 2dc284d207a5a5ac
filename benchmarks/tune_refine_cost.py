"""One ``hmc-jax tune --refine`` evaluation against the primal flights of the same draws.

A refine evaluation (:mod:`hmc_jax.robust.tune_refine`) is N flights with K tangents in
the controls (:func:`hmc_jax.campaign.gradients.controls_jacobian`, forward mode, the
pure-JAX LMI iteration whatever the machine has); a generation is λ·N primal flights
of the per-draw program on the LMI path this process runs (the C++ CPU kernel where it
loads; with ``HMC_JAX_NO_KERNEL=1``, pure JAX as well). Both are compiled first (first
call reported apart), then run ``--repeat`` times in turn on the same N draws of the
study, in the same process. The result is the cost of one derivative flight in primal
flights, ``ratio_derivative_flight_to_primal_flight``: what "the same number of flights"
has to be charged when refine is compared with CMA-ES (docs/tuning.md).

    python benchmarks/tune_refine_cost.py --study studies/mc/aero_wide.toml --duration 2 \
        --out benchmarks/results-tune-refine-cost-avx2.json
"""
from __future__ import annotations

import argparse
import json
import sys
import tomllib
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from hmc_jax.campaign import draws as D  # noqa: E402
from hmc_jax.campaign.gradients import controls_jacobian  # noqa: E402
from hmc_jax.loops import engine  # noqa: E402
from hmc_jax.loops.settings import lmi_kernel  # noqa: E402
from hmc_jax.robust import tunable  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the benchmarks' helpers
import _timing  # noqa: E402
from hmc_jax.robust.tune import Flyer  # noqa: E402

PARAMS = "mpc.r_weight=1:1000:log,model.beta.g=1e-4:1.5e-3:log,model.phi.g=1e-3:1e-2:log"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", default="studies/mc/aero_wide.toml")
    ap.add_argument("--duration", type=float, default=2.0, help="flight, s (shortened; "
                    "0: the study's own)")
    ap.add_argument("--params", default=PARAMS, help="the tuned parameters (K tangents)")
    ap.add_argument("--candidates", type=int, default=4, help="λ of the generation")
    ap.add_argument("--draws", type=int, default=32)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    table = tomllib.loads(Path(a.study).read_text())
    if a.duration > 0:
        table["sim"]["duration_s"] = a.duration
        table["sim"]["settle_s"] = min(table["sim"].get("settle_s", 0.0), 0.5 * a.duration)
    base = tunable.candidate_study(table, {})
    ps = tunable.parse(a.params, base, table)
    own = tunable.study_values(ps, base)
    N, K = a.draws, a.candidates
    rows = D.sample(base, range(N), seed=base.campaign.seed, total=N)
    fly = Flyer(table, {}, rows, base.campaign.seed, None)
    batch = D.engine_draws(base, rows, base.campaign.seed)
    T = tunable.controls_tangent(fly.controls, ps, own)
    setup = fly.setup._replace(controls=fly.controls(own))
    ids = np.tile(rows["draw"].to_numpy(), K)
    big = D.engine_draws(base, rows.set_index("draw").loc[ids].reset_index(), base.campaign.seed)
    per = tunable.stack([fly.controls(own)] * K, N)
    run = {"generation": lambda: engine.run_jit(setup.config, per, big),
           "refine_evaluation": lambda: controls_jacobian(base, setup, batch, T)}
    first, times = _timing.in_turn(run, a.repeat)
    med = {k: float(np.median(v)) for k, v in times.items()}
    per_flight = {"primal": med["generation"] / (K * N), "derivative": med["refine_evaluation"] / N}
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import _machine
    res = {"study": a.study, "duration_s": a.duration or base.sim.duration_s,
           "steps": base.n_steps, "params": a.params, "tangents": len(ps),
           "candidates": K, "draws": N, "repeat": a.repeat, "first_call_s": first,
           "seconds": times, "median_s": med, "seconds_per_flight": per_flight,
           "ratio_derivative_flight_to_primal_flight": per_flight["derivative"] / per_flight["primal"],
           "lmi_kernel": {"primal": lmi_kernel(setup.config)["label"],
                          "derivative": lmi_kernel(setup.config, derivative=True)["label"]},
           "resolve": setup.config.resolve, "machine": _machine.info()}
    print(json.dumps({k: res[k] for k in ("median_s", "seconds_per_flight",
                                          "ratio_derivative_flight_to_primal_flight",
                                          "lmi_kernel", "first_call_s")}, indent=1))
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
