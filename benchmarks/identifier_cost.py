"""Cost of the gray identifier per draw-step (three channels), old QR path against the new default.

    python benchmarks/identifier_cost.py [--draws 64] [--steps 200] [--json OUT.json]

What is timed, in one process, on the same windows: the engine's per-step pattern,
``identify`` then ``push``, for ``channels`` channels vmapped inside ``draws`` draws
vmapped (as ``hmc_jax.loops.engine`` nests them), jitted, inside a ``lax.scan`` over
``steps`` steps (so no per-step dispatch is counted). ``old``: the Householder-QR solve
on the window's buffers (``IdentifierConfig(solver="qr")``, the only path before) with
the buffer-only push it had; ``new``: the default ``IdentifierConfig`` (sliding Gram
sums, unrolled Cholesky) with ``window_push``. Both start from the same full windows
(``gray_id.window_of``) of closed-loop-like data (``closed_loop``) and are fed the same
samples. Times are the best of ``repeats`` runs (the median is reported too), in µs of
wall time per draw-step for all channels; ``ratio`` = old/new. The CPU time of the
process (all threads) per draw-step and the load averages before and after come with
them: other processes on the machine inflate wall times, the QR path's far more. The
largest difference between the two estimates over the run, in units of the prior
scale σ, is reported too.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import hmc_jax  # noqa: F401,E402  (float64)
from hmc_jax.models import gray_id  # noqa: E402

#: α channel (READING.md §2; m1, m2, Δ chosen), the truth of the generated data.
THETA = np.array([1.9968, -1.0032, 2.4e-3, 0.003, -0.002, 1e-5])
#: The paper's α box for f1, f2, g; m1, m2 ∈ ±0.01, Δ ∈ ±1e-3 rad (tests/test_gray_id.py).
BOX_LO = np.array([1.9968, -1.0032, 2.2754e-3, -0.01, -0.01, -1e-3])
BOX_HI = np.array([2.0032, -0.9968, 2.5363e-3, 0.01, 0.01, 1e-3])
TARGET_US = 10.0


def closed_loop(steps, seed, noise=0.0, theta=THETA):
    """Closed-loop-like channel data in rad: y (steps+1,), u, c1, c2 (steps,).

    The characteristic model driven by a PID-like law tracking a command that varies
    slowly in 0.055-0.095 rad (8 s period at 100 Hz); c1, c2 smooth sinusoids (0.02,
    0.01 rad) plus slow random walks; y measured with white noise of std ``noise``
    (which the regulator sees too). y stays within about 0.05-0.1 rad.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(steps + 1) * 0.01
    ph = rng.uniform(0, 2 * np.pi, 3)
    ycmd = 0.075 + 0.02 * np.sin(2 * np.pi * t / 8 + ph[0])
    c1 = 0.02 * np.sin(2 * np.pi * t / 5 + ph[1]) + np.cumsum(rng.standard_normal(steps + 1)) * 2e-4
    c2 = 0.01 * np.cos(2 * np.pi * t / 7 + ph[2]) + np.cumsum(rng.standard_normal(steps + 1)) * 2e-4
    y = np.full(steps + 1, 0.075)
    ym = y + noise * rng.standard_normal(steps + 1)
    u, e = np.zeros(steps), 0.0
    for k in range(steps):
        e += ym[k] - ycmd[k]
        u[k] = -12.0 * (ym[k] - ycmd[k]) - 30.0 * (ym[k] - ym[max(k - 1, 0)]) - 0.3 * e
        if k >= 1:
            y[k + 1] = theta @ [y[k], y[k - 1], u[k], c1[k], c2[k], 1.0]
            ym[k + 1] = y[k + 1] + noise * rng.standard_normal()
    return ym, u, c1[:steps], c2[:steps]


def _old_push(w: gray_id.Window, y_new, u, c1, c2) -> gray_id.Window:
    """The window push before the sliding solver: shift the four buffers, nothing else."""
    shift = lambda buf, v: jnp.concatenate([buf[1:], jnp.asarray(v, buf.dtype)[None]])  # noqa: E731
    return w._replace(y=shift(w.y, y_new), u=shift(w.u, u), c1=shift(w.c1, c1),
                      c2=shift(w.c2, c2), count=jnp.minimum(w.count + 1, w.y.shape[0]))


def _program(config, push):
    """jit(scan over steps of: identify every channel of every draw, then push)."""
    def ident(w, prior):
        return gray_id.identify_window(w, prior, config)

    # channels inside draws, as the engine nests them: the prior is per channel only
    ident_b = jax.vmap(jax.vmap(ident, in_axes=(0, 0)), in_axes=(0, None))
    push_b = jax.vmap(jax.vmap(push))

    def run(w, prior, xs):
        def body(w, x):  # x (draws, channels, 4)
            est = ident_b(w, prior)
            w = push_b(w, x[..., 0], x[..., 1], x[..., 2], x[..., 3])
            return w, est.theta
        return jax.lax.scan(body, w, xs)[1]

    return jax.jit(run)


def measure(draws=64, channels=3, steps=200, window=100, noise=1.7e-3, repeats=5) -> dict:
    """Time old (QR) and new (default) identification; see the module docstring."""
    N = window
    data = [closed_loop(N + steps, 1000 * d + c, noise) for d in range(draws)
            for c in range(channels)]
    y, u, c1, c2 = (np.stack(a).reshape(draws, channels, -1) for a in zip(*data))
    w0 = jax.vmap(jax.vmap(gray_id.window_of))(
        *(jnp.asarray(a) for a in (y[..., :N + 1], u[..., :N], c1[..., :N], c2[..., :N])))
    xs = jnp.asarray(np.stack([y[..., N + 1:], u[..., N:], c1[..., N:], c2[..., N:]], axis=-1)
                     .transpose(2, 0, 1, 3))  # (steps, draws, channels, 4)
    base = gray_id.prior_from_box(BOX_LO, BOX_HI)
    prior = gray_id.Prior(*(jnp.broadcast_to(f, (channels, 6)) for f in base))
    config = gray_id.IdentifierConfig(N)
    variants = {"old": _program(config._replace(solver="qr"), _old_push),
                "new": _program(config, gray_id.window_push)}
    out, times, cpu, compile_s = {}, {k: [] for k in variants}, {k: [] for k in variants}, {}
    load_before = os.getloadavg()
    for k, f in variants.items():
        t = time.perf_counter()
        out[k] = np.asarray(jax.block_until_ready(f(w0, prior, xs)))
        compile_s[k] = time.perf_counter() - t
    for _ in range(repeats):  # interleaved, so a change of machine load hits both
        for k, f in variants.items():
            t, c = time.perf_counter(), time.process_time()
            jax.block_until_ready(f(w0, prior, xs))
            times[k].append((time.perf_counter() - t) / (steps * draws) * 1e6)
            cpu[k].append((time.process_time() - c) / (steps * draws) * 1e6)
    best = {k: min(v) for k, v in times.items()}
    diff = np.abs(out["old"] - out["new"]) / np.asarray(base.scale)
    return {
        "draws": draws, "channels": channels, "window": N, "steps": steps,
        "noise_rad": noise, "repeats": repeats,
        "old_qr_us_per_draw_step": best["old"],
        "new_us_per_draw_step": best["new"],
        "ratio_old_over_new": best["old"] / best["new"],
        "old_qr_us_per_draw_step_median": float(np.median(times["old"])),
        "new_us_per_draw_step_median": float(np.median(times["new"])),
        "old_qr_cpu_us_per_draw_step": min(cpu["old"]),
        "new_cpu_us_per_draw_step": min(cpu["new"]),
        "load_average_1min_before_after": [load_before[0], os.getloadavg()[0]],
        "target_us_per_draw_step": TARGET_US,
        "target_met": bool(best["new"] <= TARGET_US),
        "max_abs_theta_diff_over_prior_scale": float(diff.max()),
        "max_abs_theta_diff_over_prior_scale_per_entry": [float(v) for v in diff.max((0, 1, 2))],
        "compile_s": compile_s,
        "new_solver": config.solver,
        "jax": jax.__version__, "device": str(jax.devices()[0]), "cpu_count": os.cpu_count(),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=64)
    ap.add_argument("--channels", type=int, default=3)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    res = measure(args.draws, args.channels, args.steps, repeats=args.repeats)
    import _machine
    res["machine"] = _machine.info()
    text = json.dumps(res, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")


if __name__ == "__main__":
    main()
