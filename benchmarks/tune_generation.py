"""One generation of ``hmc-jax tune`` against one campaign chunk of as many flights.

Issue 33's target: a generation of 16 candidates × 64 common draws (per-draw controls,
:class:`hmc_jax.loops.engine.Controls` with a leading axis) flies in at most 1.5× the
time of one 1,024-draw campaign chunk (shared controls). Both programs are compiled
first (compile times reported apart), then each is run ``--repeat`` times in turn, on
the same machine in the same process: the baseline is the chunk of the 64 draws tiled
16 times under the study's own controls, the generation is the same batch with 16
different candidates (the study's own and 15 CMA-like perturbations of ``mpc.r_weight``
and ``model.beta.g``). The ratio of their median wall times is the result.

    python benchmarks/tune_generation.py --study studies/mc/aero_wide.toml --duration 1.5 \
        --out benchmarks/results-tune-generation-16x64-avx2.json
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
from hmc_jax.loops import engine  # noqa: E402
from hmc_jax.loops.settings import controls, engine_setup, lmi_kernel  # noqa: E402
from hmc_jax.robust import tunable  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the benchmarks' helpers
import _timing  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", default="studies/mc/aero_wide.toml")
    ap.add_argument("--duration", type=float, default=2.0, help="flight, s (shortened)")
    ap.add_argument("--candidates", type=int, default=16)
    ap.add_argument("--draws", type=int, default=64)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    table = tomllib.loads(Path(a.study).read_text())
    table["sim"]["duration_s"] = a.duration
    table["sim"]["settle_s"] = min(table["sim"].get("settle_s", 0.0), 0.5 * a.duration)
    base = tunable.candidate_study(table, {})
    K, N = a.candidates, a.draws
    rows = D.sample(base, range(N), seed=0, total=N)
    ids = np.tile(rows["draw"].to_numpy(), K)
    batch = D.engine_draws(base, rows.set_index("draw").loc[ids].reset_index(), 0)
    setup = engine_setup(base)
    rng = np.random.default_rng(0)
    own = tunable.study_values((tunable.Param("mpc.r_weight", 1, 1000, True),
                                tunable.Param("model.beta.g", 1e-4, 1e-2, True)), base)
    cands = [own] + [{"mpc.r_weight": own["mpc.r_weight"] * float(np.exp(rng.normal(0, 0.5))),
                      "model.beta.g": own["model.beta.g"] * float(np.exp(rng.normal(0, 0.3)))}
                     for _ in range(K - 1)]
    ridge = jax.numpy.asarray(base.identifier.ridge)
    per = tunable.stack([controls(tunable.candidate_study(table, c))._replace(ridge=ridge)
                         for c in cands], N)
    run = {"chunk": lambda: engine.run_jit(setup.config, setup.controls, batch),
           "generation": lambda: engine.run_jit(setup.config, per, batch)}
    compile_s, times = _timing.in_turn(run, a.repeat)
    med = {k: float(np.median(v)) for k, v in times.items()}
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import _machine
    res = {"study": a.study, "duration_s": a.duration, "steps": base.n_steps,
           "candidates": K, "draws": N, "flights": K * N, "repeat": a.repeat,
           "first_call_s": compile_s, "seconds": times, "median_s": med,
           "ratio_generation_to_chunk": med["generation"] / med["chunk"],
           "target_ratio": 1.5, "lmi_kernel": lmi_kernel(setup.config)["label"],
           "resolve": setup.config.resolve, "machine": _machine.info()}
    print(json.dumps({k: res[k] for k in ("median_s", "ratio_generation_to_chunk",
                                          "lmi_kernel", "first_call_s")}, indent=1))
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
