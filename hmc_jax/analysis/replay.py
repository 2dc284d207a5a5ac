"""``hmc-jax replay DIR --draw I``: rerun one draw of a campaign from its folder alone.

The draw's inputs come from the folder's ``study.toml``, its seed and its index (every
draw derives from those alone, docs/dispersions.md; in a search or subset-simulation
folder, whose values an algorithm chose, they are the row's stored values); it runs at the batch size and
position it had in its chunk (``batch_size``, ``batch_index`` columns), beside the
draws it ran with (under ``tracking`` and ``cached`` a draw's re-solves are gathered
with its batch-mates', so they matter to the last bits), so the engine runs the same
compiled arithmetic on the same batch and its row is reproduced exactly (compared to
1e-9 below). ``--alone`` runs it as a batch of one instead: faster, agreeing to about
1e-5 rad (docs/engine.md). Writes ``trajectory.parquet``, ``replay.json`` (the stored
row, the replayed row and their largest difference; strict JSON, a missing value
``null``) and the single-run figures, all at once into the output folder. A metric NaN in
one row only differs by +inf: never reproduced.

Bitwise holds on the same LMI path only: a row records the path it ran in
(``lmi_kernel``: the C++ CPU kernel ``"ffi/avx2x4"`` or ``"jax"``), and a replay in a
process that runs the other one (``HMC_JAX_NO_KERNEL``, no compiler, another machine)
says so (``lmi_kernel_note``): the two agree to rounding per step, which the closed
loop's discrete decisions can amplify. A row without the column (an older folder) is
replayed as before, without a note.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..campaign.chunks import replay_kernel, run_draw
from ..campaign.folder import KERNEL_COLUMN
from ..campaign.draws import draw_study, sample
from ..errors import AnalysisError
from ..files import check_replaceable, replace_folder, write_json, write_parquet
from .plots import write_figures
from .statistics import load_campaign

#: the replayed row must reproduce every numeric metric to this absolute tolerance
TOLERANCE = 1e-9
#: the files of a replay folder (an existing folder holding only these may be replaced)
REPLAY_FILES = ("trajectory.parquet", "replay.json", "*.png")


def _mates(df: pd.DataFrame, draw: int, size: int, index: int) -> list[int] | None:
    """The draws of ``draw``'s batch, in order: a campaign chunk, a search generation or
    a subset-simulation batch is a run of consecutive draw indices, each at
    ``batch_index`` = its position; None where the table does not show one whole."""
    first = draw - index
    same = sorted(int(d) for d in df.loc[(df["draw"] - df["batch_index"]) == first, "draw"])
    if not same or same != list(range(first, first + len(same))) or len(same) > size:
        return None
    return same


def _path_words(label: str, reason: str | None = None) -> str:
    """An LMI path's label in words: "the CPU kernel (ffi/avx2x4)", "pure JAX (why)"."""
    if label.startswith("ffi/"):
        return f"the CPU kernel ({label})"
    if label == "jax":
        return "pure JAX" + (f" ({reason})" if reason else "")
    return f"the LMI paths {label}" + (f" ({reason})" if reason else "")


def kernel_note(stored: str | None, now: dict, manifest_kernel: dict | None = None
                ) -> str | None:
    """The line saying that the row ``stored`` (its ``lmi_kernel`` label; None: not
    recorded) ran in another LMI path than this process's ``now``
    (:func:`hmc_jax.campaign.chunks.replay_kernel`), or in another build of the kernel
    than the manifest's (``manifest_kernel``, the folder's ``lmi_kernel``); None when
    they are the same or the row's is unknown."""
    if stored is None or stored == "unknown":
        return None
    tail = "expect differences at rounding level that closed-loop decisions can amplify"
    if stored != now["label"]:
        return (f"this draw ran with {_path_words(stored)}; this replay runs "
                f"{_path_words(now['label'], now.get('reason'))}: {tail}")
    built = (manifest_kernel or {}).get("key")
    if (now.get("path") == "ffi" and (manifest_kernel or {}).get("label") == stored
            and built and now.get("key") and built != now["key"]):
        return (f"this draw ran with another build of the CPU kernel ({stored}, key "
                f"{built}) than this replay's (key {now['key']}): {tail}")
    return None


def replay(folder: str | Path, draw: int, out: str | Path | None = None, *,
           alone: bool = False, figures: bool = True) -> dict:
    """Rerun draw ``draw`` of the campaign in ``folder``; returns the comparison dict."""
    folder = Path(folder)
    if out is not None:
        out = check_replaceable(out, "--out", REPLAY_FILES)
    df, study, manifest = load_campaign(folder)
    n = len(df)
    if n == 0:
        raise AnalysisError(f"--draw = {draw!r}: the campaign folder {str(folder)!r} has no "
                            "draws (draws.parquet has no rows)")
    if not 0 <= int(draw) < n or not (df["draw"] == int(draw)).any():
        raise AnalysisError(f"--draw = {draw!r}: outside the campaign's draws; allowed: 0 to "
                            f"{n - 1} ({n} draws)")
    if out is None:
        out = check_replaceable(folder / "replay" / f"draw-{int(draw):06d}",
                        "--out (default DIR/replay/draw-I)", REPLAY_FILES)
    stored = df.loc[df["draw"] == int(draw)].iloc[0]
    seed = int(stored["seed"])
    if manifest["identity"].get("kind") in ("search", "rare"):
        # an algorithm chose the values: they are the row's (stored exactly, float64)
        names = list(study.dispersions.names())
        table = df[["draw"] + names].sort_values("draw", ignore_index=True)
    else:
        table = sample(study, range(n), seed=seed, total=n)
    size, index, mates = 1, 0, None
    if not alone and "batch_size" in df.columns:
        size, index = int(stored["batch_size"]), int(stored["batch_index"])
        mates = _mates(df, int(draw), size, index)
    row, traj = run_draw(study, table, int(draw), seed, batch_size=size, batch_index=index,
                         mates=mates)
    recorded = stored.get(KERNEL_COLUMN)
    recorded = None if recorded is None or pd.isna(recorded) else str(recorded)
    now = replay_kernel(study)
    new = row.iloc[0]
    diffs = {}
    for c in row.columns:
        if c in stored.index and pd.api.types.is_numeric_dtype(row[c]) and \
                not pd.api.types.is_bool_dtype(row[c]):
            a, b = float(new[c]), float(stored[c])
            if np.isnan(a) or np.isnan(b):  # NaN in one row only: not reproduced
                diffs[c] = 0.0 if (np.isnan(a) and np.isnan(b)) else float("inf")
            else:
                diffs[c] = abs(a - b) if a != b else 0.0  # inf == inf: the same
    if not diffs:
        raise AnalysisError(f"draws table of {str(folder)!r}: no numeric metric column shared "
                            "with the replayed row; nothing to compare")
    worst = max(diffs, key=diffs.get)
    result = {"folder": str(folder), "draw": int(draw), "seed": seed,
              "batch_size": size, "batch_index": index, "alone": alone,
              "status_stored": stored["status"], "status_replayed": new["status"],
              "passed_stored": bool(stored["passed"]), "passed_replayed": bool(new["passed"]),
              "max_abs_diff": diffs[worst], "max_abs_diff_column": worst,
              "lmi_kernel_stored": recorded, "lmi_kernel_replayed": now["label"],
              "lmi_kernel_note": kernel_note(recorded, now, manifest.get("lmi_kernel")),
              "tolerance": TOLERANCE if not alone else None,
              "reproduced": bool(diffs[worst] <= TOLERANCE and
                                 stored["status"] == new["status"]),
              "replayed_row": {k: (v.item() if hasattr(v, "item") else v)
                               for k, v in new.items()}}
    def fill(tmp: Path):
        write_parquet(tmp / "trajectory.parquet", traj)
        if figures:
            result["figures"] = write_figures(traj, draw_study(study, table.iloc[int(draw)]),
                                              tmp)
        write_json(tmp / "replay.json", result)

    replace_folder(out, fill)  # the replay folder appears whole, or not at all
    result["out"] = str(out)
    return result
