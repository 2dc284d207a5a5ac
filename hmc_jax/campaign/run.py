"""Campaign runner: thousands of draws in chunks, resumable, one Parquet row per draw.

Folder layout of ``hmc-jax campaign STUDY.toml --draws N --out DIR``::

    DIR/manifest.json          identity (study, seed, sampler, draws) + versions + timings
    DIR/study.toml             the study file as given
    DIR/chunks/draws-A-B.parquet   one file per finished chunk (draws A..B), atomic
    DIR/draws.parquet          all rows, written once every chunk is done
    DIR/trajectories/draw-I.parquet   full trajectories of selected draws (optional)

Every file is written to a temporary name and renamed, so an interrupted campaign
(Ctrl-C, killed) leaves only whole chunks; the same command again runs the draws that
no chunk holds yet, never redoing, duplicating or losing one. A folder holding a
different campaign (another study, seed, sampler or draw count) is refused.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd

from .. import __version__
from ..loops import settings as assemble, engine
from . import draws as dispersions, records
from ..models import noise
from ..errors import HmcError
from ..study import Study, load


class CampaignError(HmcError):
    """Bad campaign input or a folder that holds another campaign."""


def _study_digest(study: Study) -> str:
    blob = json.dumps(dataclasses.asdict(study), sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def _git_revision() -> str | None:
    try:
        here = Path(__file__).resolve().parent
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True,
                             text=True, timeout=10)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _versions() -> dict:
    import cvxpy
    import jax
    import jaxlib
    import scipy
    v = {"hmc_jax": __version__, "python": platform.python_version(), "jax": jax.__version__,
         "jaxlib": jaxlib.__version__, "numpy": np.__version__, "scipy": scipy.__version__,
         "cvxpy": cvxpy.__version__, "pandas": pd.__version__}
    try:
        import clarabel
        v["clarabel"] = getattr(clarabel, "__version__", "unknown")
    except ImportError:
        pass
    v["devices"] = [str(d) for d in jax.devices()]
    return v


def _write_atomic(path: Path, write) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _write_json(path: Path, obj) -> None:
    _write_atomic(path, lambda p: p.write_text(json.dumps(obj, indent=2, default=str) + "\n"))


def _write_parquet(path: Path, df: pd.DataFrame) -> None:
    _write_atomic(path, lambda p: df.to_parquet(p, index=False))


def identity(study: Study, draws: int, seed: int, sampler: str, resolve: str) -> dict:
    """What makes two campaigns the same campaign."""
    return {"study_name": study.study.name, "study_sha256": _study_digest(study),
            "draws": draws, "seed": seed, "sampler": sampler, "resolve": resolve}


def _check_folder(out: Path, ident: dict) -> dict | None:
    """Existing manifest of the same campaign, None for a fresh folder; else refuse."""
    man = out / "manifest.json"
    if not out.exists():
        return None
    if not man.exists():
        if any(out.iterdir()):
            raise CampaignError(f"--out {str(out)!r}: the folder exists, is not empty and holds "
                                "no campaign (no manifest.json); choose a new or empty folder")
        return None
    old = json.loads(man.read_text())
    diff = {k: (old.get("identity", {}).get(k), v) for k, v in ident.items()
            if old.get("identity", {}).get(k) != v}
    if diff:
        what = "; ".join(f"{k}: folder has {a!r}, this run {b!r}" for k, (a, b) in diff.items())
        raise CampaignError(f"--out {str(out)!r} holds a different campaign ({what}); "
                            "nothing was overwritten")
    return old


def done_draws(out: Path) -> set[int]:
    """Draw indices held by the finished chunk files."""
    done: set[int] = set()
    for f in sorted((out / "chunks").glob("draws-*.parquet")):
        done.update(int(d) for d in pd.read_parquet(f, columns=["draw"])["draw"])
    return done


def _chunks(todo: Sequence[int], size: int):
    for i in range(0, len(todo), size):
        yield list(todo[i:i + size])


def run_campaign(study_path: str | Path, out: str | Path, *, draws: int | None = None,
                 chunk: int | None = None, seed: int | None = None,
                 trajectories: Sequence[int] = (), progress: bool = True) -> Path:
    """Run (or resume) a campaign; returns the path of ``draws.parquet``."""
    study_path, out = Path(study_path), Path(out)
    study = load(study_path)
    camp = study.campaign
    n = camp.draws if draws is None else draws
    m = min(camp.chunk, n) if chunk is None else chunk
    sd = camp.seed if seed is None else seed
    if n < 1:
        raise CampaignError(f"--draws = {n!r}: must be >= 1")
    if m < 1 or m > n:
        raise CampaignError(f"--chunk = {m!r}: must be between 1 and --draws = {n}")
    if sd < 0:
        raise CampaignError(f"--seed = {sd!r}: must be >= 0")
    if camp.sampler == "saltelli":
        from .sampling import saltelli_base
        d = len(study.dispersions.random_names())
        try:
            saltelli_base(d, n)
        except ValueError as exc:
            raise CampaignError(str(exc).replace("campaign.draws", "--draws")) from None
    bad = [i for i in trajectories if not 0 <= i < n]
    if bad:
        raise CampaignError(f"--trajectories {bad!r}: draw indices must lie in [0, {n})")
    ident = identity(study, n, sd, camp.sampler, study.lmi.resolve)
    old = _check_folder(out, ident)

    (out / "chunks").mkdir(parents=True, exist_ok=True)
    if old is None:
        (out / "study.toml").write_text(study_path.read_text())
    manifest = {"identity": ident, "study_file": str(study_path), "chunk": m,
                "versions": _versions(), "git_revision": _git_revision(),
                "status": "running", "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "runs": (old or {}).get("runs", [])}
    _write_json(out / "manifest.json", manifest)

    table = dispersions.sample(study, range(n), seed=sd, total=n)
    done = done_draws(out)
    todo = [i for i in range(n) if i not in done]
    cfg = assemble.engine_config(study, resolve=study.lmi.resolve,
                                 theta_tol=study.lmi.theta_tol)
    ctl = assemble.controls(study)
    t_run = time.perf_counter()
    timings: dict = {"chunks": []}
    bar = None
    if progress and todo:
        from tqdm import tqdm
        bar = tqdm(total=n, initial=n - len(todo), unit="draw", desc=study.study.name,
                   file=sys.stderr, smoothing=0.1)
    for ids in _chunks(todo, m):
        t0 = time.perf_counter()
        rows = _run_chunk(study, table, ids, m, sd, cfg, ctl)
        dt = time.perf_counter() - t0
        timings.setdefault("first_chunk_s_with_compile", dt)
        timings["chunks"].append({"draws": len(ids), "seconds": dt})
        _write_parquet(out / "chunks" / f"draws-{ids[0]:06d}-{ids[-1]:06d}.parquet", rows)
        if bar is not None:
            bar.update(len(ids))
    if bar is not None:
        bar.close()

    allrows = pd.concat([pd.read_parquet(f) for f in sorted((out / "chunks").glob("*.parquet"))],
                        ignore_index=True).sort_values("draw", ignore_index=True)
    if len(allrows) != n or allrows["draw"].duplicated().any():
        raise RuntimeError(f"campaign {out}: {len(allrows)} rows for {n} draws")  # a bug
    _write_parquet(out / "draws.parquet", allrows)
    if trajectories:
        (out / "trajectories").mkdir(exist_ok=True)
        for i in trajectories:
            _write_parquet(out / "trajectories" / f"draw-{i:06d}.parquet",
                           trajectory(study, table, i, sd))
    manifest["runs"].append({"draws_run": len(todo), "seconds": time.perf_counter() - t_run,
                             **timings})
    C = len(study.channels)
    channel_steps = n * study.n_steps * C
    manifest.update(status="complete", finished=time.strftime("%Y-%m-%dT%H:%M:%S"),
                    passed=int(allrows["passed"].sum()),
                    # the LMI layer's health over the whole campaign (issue 8): an
                    # applied gain without a certificate must never happen
                    lmi={"channel_steps": channel_steps,
                         "uncertified_gains_applied": _total(allrows, "lmi_uncertified_applied"),
                         "fallback_steps": _total(allrows, "lmi_fallback_steps"),
                         "resolves": _total(allrows, "lmi_resolves"),
                         "budget_hits": _total(allrows, "lmi_budget_hits")})
    _write_json(out / "manifest.json", manifest)
    return out / "draws.parquet"


def _total(rows: pd.DataFrame, column: str) -> int | None:
    """Sum of an integer column (None for a folder written before it existed)."""
    return int(rows[column].sum()) if column in rows.columns else None


def draw_inputs(study: Study, table: pd.DataFrame, ids: Sequence[int], seed: int):
    """Per-draw studies and the engine's stacked Draw batch for draw indices ``ids``."""
    studies = [dispersions.draw_study(study, table.loc[table["draw"] == i].iloc[0])
               for i in ids]
    batch = assemble.stack([assemble.draw(s, noise.run_key(seed, i))
                            for s, i in zip(studies, ids)])
    return studies, batch


def _run_chunk(study, table, ids, size, seed, cfg, ctl) -> pd.DataFrame:
    # Pad the last chunk to the chunk size with copies of its first draw, so every
    # chunk has the same shape and nothing recompiles; padded rows are dropped.
    padded = list(ids) + [ids[0]] * (size - len(ids))
    _, batch = draw_inputs(study, table, padded, seed)
    try:
        out = engine.run_jit(cfg, ctl, batch)
        out = type(out)(*(None if v is None else _host(v) for v in out))
        rows = records.outcome_rows(out, study, np.asarray(padded))[: len(ids)]
    except Exception as exc:  # noqa: BLE001 - one failing chunk is data, not a crash
        rows = pd.DataFrame({"draw": ids, "status": f"error: {type(exc).__name__}: {exc}",
                             "passed": False})
    rows.insert(1, "seed", seed)
    # where the draw ran: a replay in a batch of the same size at the same position runs
    # the same compiled arithmetic, bitwise (tests/test_engine.py); a batch of one agrees
    # only to ~1e-5 rad (docs/engine.md)
    rows["batch_size"] = size
    rows["batch_index"] = np.arange(len(ids))
    params = table.set_index("draw").loc[list(ids)].reset_index(drop=True)
    return pd.concat([rows.iloc[:, :2], params, rows.iloc[:, 2:]], axis=1)


def _host(tree):
    import jax
    return jax.tree_util.tree_map(np.asarray, tree)


def trajectory(study: Study, table: pd.DataFrame, i: int, seed: int) -> pd.DataFrame:
    """Full per-step trajectory of draw ``i`` from the engine (record mode, alone)."""
    return replay_run(study, table, i, seed)[1]


def replay_run(study: Study, table: pd.DataFrame, i: int, seed: int, batch_size: int = 1,
               batch_index: int = 0) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Rerun draw ``i``: ``(its record row, its per-step trajectory)``.

    The draw runs at ``batch_index`` of a batch of ``batch_size`` copies of itself: with
    the size and position it had in its campaign chunk (the ``batch_size``,
    ``batch_index`` columns) the engine runs the same compiled arithmetic on it, so
    the row is reproduced exactly (an ``every_step`` draw's result does not depend on
    its batch-mates, tests/test_engine.py). ``batch_size=1`` is faster and agrees to
    about 1e-5 rad (docs/engine.md).
    """
    cfg = assemble.engine_config(study, resolve=study.lmi.resolve,
                                 theta_tol=study.lmi.theta_tol, record=True)
    _, batch = draw_inputs(study, table, [i] * batch_size, seed)
    cmd = np.asarray(batch.command[0])
    out = _host(engine.run_jit(cfg, assemble.controls(study), batch))
    j = batch_index
    one = _element(out, j)
    row = records.outcome_rows(one, study, np.asarray([i]))
    rec = {k: v[:, j:j + 1] for k, v in out.trajectory.items()}
    from ..models.units import RAD
    df = pd.DataFrame({"t_s": rec["t_s"][:, 0]})
    for j, nm in enumerate(("alpha", "beta", "phi")):
        df[f"{nm}_deg"] = rec["angles"][:, 0, j] * RAD
        df[f"{nm}_cmd_deg"] = float(cmd[j]) * RAD
    for j, nm in enumerate(("wx", "wy", "wz")):
        df[f"{nm}_deg_s"] = rec["rates"][:, 0, j] * RAD
    for j, nm in enumerate(("da", "de", "dr")):
        df[f"{nm}_cmd_deg"] = rec["delta_cmd"][:, 0, j] * RAD
        df[f"{nm}_deg"] = rec["delta"][:, 0, j] * RAD
    for c, ch in enumerate(study.channels):
        for p, name in enumerate(("f1", "f2", "g", "m1", "m2", "delta")):
            df[f"{ch}_{name}_hat"] = rec["theta"][:, 0, c, p]
        for p, name in enumerate(("f1", "f2", "g")):
            df[f"{ch}_{name}_true"] = rec["truth"][:, 0, c, p]
        df[f"{ch}_uc_deg"] = rec["uc"][:, 0, c] * RAD
        df[f"{ch}_certified"] = rec["certified"][:, 0, c]
        df[f"{ch}_solved"] = rec["solved"][:, 0, c]
    return row, df


def _element(out: engine.Outcome, j: int) -> engine.Outcome:
    """Element ``j`` of a host-side batch outcome, as a batch of one (no trajectory)."""
    import jax
    sl = lambda t: jax.tree_util.tree_map(lambda v: v[j:j + 1], t)  # noqa: E731
    return engine.Outcome(acc=sl(out.acc), theta=out.theta[j:j + 1], truth=out.truth[j:j + 1],
                          status=out.status[j:j + 1], trajectory=None)
