"""The batched engine against the single-run reference path, compile-once, failures as data.

Reference: hmc_jax.loops.reference.simulate (Python loop, cvxpy + Clarabel) on the same draws
(same dispersed values, same noise stream). The two paths share the plant, identifier,
compensation and LMI problem definition; they differ in the LMI solver (JAX barrier vs
Clarabel: a within 1e-4, K within 1e-3 relative, tests/test_lmi_jax.py), so their
trajectories agree to a stated tolerance, not bitwise.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hmc_jax.loops import settings as assemble, engine, reference as simulate
from hmc_jax.campaign import draws as dispersions
from hmc_jax.analysis import metrics
from hmc_jax.models import noise
from hmc_jax import study
from hmc_jax.campaign.records import outcome_rows

TINY = Path(__file__).parent / "data" / "mc_tiny.toml"


def test_one_study_structure_is_one_program_key():
    """The fast tier's test of this module (no compile): the engine's static
    configuration is the compile key, so two loads of one study give equal, hashable
    configurations (one program), and what the engine compiles anew for differs:
    the LMI policy, recording, the number of steps."""
    a = assemble.engine_config(study.load(TINY), resolve="tracking")
    b = assemble.engine_config(study.load(TINY), resolve="tracking")
    assert a == b and hash(a) == hash(b)
    assert a != assemble.engine_config(study.load(TINY), resolve="every_step")
    assert a != assemble.engine_config(study.load(TINY), resolve="tracking", record=True)
    assert a.n_steps == 150 and a.channels == ("alpha", "beta", "phi")


@pytest.fixture(scope="module")
def setup():
    st = study.load(TINY)
    table = dispersions.sample(st, range(3), seed=7, total=6)
    studies = [dispersions.draw_study(st, table.iloc[i]) for i in range(3)]
    batch = dispersions.engine_draws(st, table, seed=7)
    cfg = assemble.engine_config(st, resolve="every_step", record=True)
    ctl = assemble.controls(st)
    out = engine.run_jit(cfg, ctl, batch)
    return st, table, studies, batch, cfg, ctl, out


def test_batch_equals_single_runs_of_the_reference_path(setup):
    st, table, studies, batch, cfg, ctl, out = setup
    rows = outcome_rows(out, st, np.arange(3))
    for i, s in enumerate(studies):
        ref = simulate.simulate(s, noise_key=noise.run_key(7, i))
        tr = ref.trajectory
        alpha_engine = np.asarray(out.trajectory["angles"])[:, i, 0]
        # Stated tolerance: 1e-3 deg on alpha along the whole run.
        np.testing.assert_allclose(np.degrees(alpha_engine), tr["alpha_deg"], atol=1e-3)
        m = metrics.compute(tr, s)
        assert rows.loc[i, "alpha_err_deg"] == pytest.approx(m["alpha_err_deg"], abs=1e-3)
        assert rows.loc[i, "max_abs_de_deg"] == pytest.approx(m["max_abs_de_deg"], rel=1e-2)
        assert rows.loc[i, "max_abs_wy_deg_s"] == pytest.approx(m["max_abs_wy_deg_s"], rel=1e-2)


def test_second_batch_compiles_nothing(setup):
    st, table, studies, batch, cfg, ctl, out = setup
    n0 = engine.run_jit._cache_size()
    batch2 = dispersions.engine_draws(st, dispersions.sample(st, range(3, 6), seed=7, total=6),
                                      seed=7)
    engine.run_jit(cfg, ctl, batch2)
    assert engine.run_jit._cache_size() == n0


def test_a_failing_draw_is_a_row_not_a_crash(setup):
    """A draw with an absurd control power (sign flipped in the plant: the controller
    pushes the wrong way) diverges; its row says so and the other draws are unaffected."""
    st, table, studies, batch, cfg, ctl, out = setup
    import jax
    bad = batch._replace(params=batch.params._replace(
        aero=batch.params.aero._replace(kye=batch.params.aero.kye.at[1].set(-24.0))))
    out2 = engine.run_jit(cfg, ctl, bad)
    assert int(out2.status[1]) != engine.DRAW_OK
    for i in (0, 2):
        assert int(out2.status[i]) == int(out.status[i])
        np.testing.assert_allclose(np.asarray(out2.metrics.err_after[i]),
                                   np.asarray(out.metrics.err_after[i]), rtol=1e-9)
    _ = jax


def test_cached_policy_resolves_less_and_still_meets_the_bounds(setup):
    st, table, studies, batch, cfg, ctl, out = setup
    cfg_c = cfg._replace(resolve="cached")
    outc = engine.run_jit(cfg_c, ctl, batch)
    res_every = np.asarray(out.metrics.resolves).sum()
    res_cached = np.asarray(outc.metrics.resolves).sum()
    assert res_cached < res_every
    rows = outcome_rows(outc, st, np.arange(3))
    assert (rows["max_abs_de_deg"] <= 30.0).all()


def test_a_draw_does_not_depend_on_its_batch_mates(setup):
    """Draw 1 with other batch-mates (draws 2 and 0 instead of 0 and 2, same batch size
    and position) is bitwise the same run: each element of the batched interior-point
    loop stops on its own budget and convergence. Alone (a batch of one: a different
    compiled program) it agrees to 1e-5 rad: XLA's rounding differs with the batch
    size, and where the LMI's optimal face is flat in K (docs/lmi.md) a last-bit change
    of the iterates moves the returned gain along that face."""
    st, table, studies, batch, cfg, ctl, out = setup
    import jax
    swapped = jax.tree_util.tree_map(lambda v: v[np.array([2, 1, 0])], batch)
    out_s = engine.run_jit(cfg, ctl, swapped)
    one = jax.tree_util.tree_map(lambda v: v[1:2], batch)
    out1 = engine.run_jit(cfg, ctl, one)
    for name in ("angles", "delta_cmd", "K"):
        ref = np.asarray(out.trajectory[name])[:, 1]
        np.testing.assert_array_equal(np.asarray(out_s.trajectory[name])[:, 1], ref,
                                      err_msg=name)
    np.testing.assert_allclose(np.asarray(out1.trajectory["angles"])[:, 0],
                               np.asarray(out.trajectory["angles"])[:, 1], rtol=0, atol=1e-5)


@pytest.mark.timeout(900)
def test_tracking_applies_only_certified_gains_and_matches_every_step(setup):
    """``resolve = "tracking"`` (one fixed-gap Newton step per control step, re-solving
    to convergence where the iterate is not certified or off the path) against the
    converged ``every_step`` run of the same draws: the same pass/fail for every
    requirement and draw, α and φ tracking errors within 1e-3°, commanded deflections
    within 0.5° (the issue's fidelity criteria). Every applied gain carries a certificate: no fallback
    to an uncertified gain, ``uncertified_applied`` is zero, and wherever the step's
    gain is the tracking iterate's, the step counts no re-solve."""
    st, table, studies, batch, cfg, ctl, out = setup
    cfg_t = cfg._replace(resolve="tracking")
    outt = engine.run_jit(cfg_t, ctl, batch)
    acc = outt.metrics
    assert int(np.asarray(acc.uncertified_applied).sum()) == 0
    assert int(np.asarray(acc.uncertified).sum()) == 0
    n_steps = cfg.n_steps
    res = np.asarray(acc.resolves)
    assert np.all(res >= 1) and np.all(res <= n_steps)  # the first step always re-solves
    # re-solves recorded per step are exactly those counted
    assert int(np.asarray(outt.trajectory["resolved"]).sum()) == int(res.sum())
    rows_t = outcome_rows(outt, st, np.arange(3))
    rows_e = outcome_rows(out, st, np.arange(3))
    assert list(rows_t["passed"]) == list(rows_e["passed"])
    from hmc_jax.analysis.statistics import requirement_flags
    ft, fe = requirement_flags(rows_t, st), requirement_flags(rows_e, st)
    assert ft.equals(fe)
    for m in ("alpha_err_deg", "phi_err_deg"):  # the tracking-error metrics
        assert np.abs(rows_t[m] - rows_e[m]).max() <= 1e-3, m
    # along the whole run, transient included (measured 1.8e-3°)
    dal = np.degrees(np.abs(np.asarray(outt.trajectory["angles"])
                            - np.asarray(out.trajectory["angles"]))).max()
    assert dal <= 5e-3
    dde = np.degrees(np.abs(np.asarray(outt.trajectory["delta_cmd"])
                            - np.asarray(out.trajectory["delta_cmd"]))).max()
    assert dde <= 0.5
