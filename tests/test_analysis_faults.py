"""report, compare and replay on bad folders and failing disks (issue 10): never a
traceback, never a half-written output folder, never a silently wrong number.

Folders are copies of the session's tiny campaign (conftest.py) with their table,
manifest counts or trajectory files edited (study.toml untouched, so its hash still
matches the manifest), or small synthetic folders for compare (no campaign run). A
full disk is simulated by making one write in the middle of an output raise
``OSError(ENOSPC)``. Strict JSON: ``json.loads`` refusing the NaN/Infinity tokens.
"""
from __future__ import annotations

import errno
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from hmc_jax.analysis import compare as compare_mod
from hmc_jax.analysis import replay as replay_mod
from hmc_jax.analysis import report as report_mod
from hmc_jax.cli import main

TINY = Path(__file__).parent / "data" / "mc_tiny.toml"
pytestmark = pytest.mark.timeout(1800)  # the first test pays the tiny campaign's compiles


def strict_json(path: Path):
    """The file's JSON, refusing NaN, Infinity and -Infinity (not JSON, RFC 8259)."""
    def refuse(token):
        raise ValueError(f"{path.name}: non-standard JSON token {token}")
    return json.loads(path.read_text(), parse_constant=refuse)


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.startswith("hmc-jax: error: ")]
    assert len(lines) == 1, err
    return lines[0]


def edited_copy(src: Path, dst: Path, edit=None) -> Path:
    """A copy of campaign folder ``src`` (its outputs left out) with ``edit(draws table)``
    written back and the manifest's draw count made to match."""
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("report", "compare", "replay"))
    if edit is not None:
        df = edit(pd.read_parquet(dst / "draws.parquet"))
        df.to_parquet(dst / "draws.parquet", index=False)
        man = json.loads((dst / "manifest.json").read_text())
        man["identity"]["draws"] = len(df)
        (dst / "manifest.json").write_text(json.dumps(man, indent=2))
    return dst


def all_failed(df: pd.DataFrame) -> pd.DataFrame:
    """Every draw diverged: status not ok, its metrics NaN."""
    df = df.copy()
    df["status"], df["passed"] = "diverged", False
    for c in df.columns:
        if c.startswith(("alpha_err", "phi_err", "beta_max", "max_abs_")):
            df[c] = np.nan
    return df


@pytest.fixture(scope="module")
def folders(tiny_campaign, tmp_path_factory):
    """Edited copies of the tiny campaign: ``failed`` (every draw diverged), ``one``
    (draw 0 alone), ``constant`` (every float column constant)."""
    src, _ = tiny_campaign
    root = tmp_path_factory.mktemp("faults")
    const = (lambda df: df.assign(**{c: df[c].iloc[0] for c in df.columns
                                     if df[c].dtype.kind == "f"}))
    return {"ok": src,
            "failed": edited_copy(src, root / "failed", all_failed),
            "one": edited_copy(src, root / "one", lambda df: df.iloc[:1]),
            "constant": edited_copy(src, root / "constant", const)}


def _fail_on_call(monkeypatch, module, name: str, k: int):
    """``module.name`` raises OSError(ENOSPC) on its k-th call (1-based), as a full disk."""
    real, calls = getattr(module, name), []

    def writer(*args, **kw):
        calls.append(args[0])
        if len(calls) == k:
            raise OSError(errno.ENOSPC, "No space left on device", str(args[0]))
        return real(*args, **kw)

    monkeypatch.setattr(module, name, writer)
    return calls


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


# ----------------------------------------------------------------------------- atomicity
def test_report_under_a_full_disk_leaves_the_previous_report(folders, tmp_path, monkeypatch):
    """The second of the report's text files fails to be written: no new file appears,
    no temporary is left beside the folder, the earlier report is intact byte for byte;
    a report into a new folder leaves no folder at all."""
    rep = tmp_path / "rep"
    assert main(["report", str(folders["ok"]), "--out", str(rep)]) == 0
    before = _tree(rep)
    assert set(before) == {"report.html", "report.md", "summary.json"}
    calls = _fail_on_call(monkeypatch, report_mod, "write_text", 2)
    with pytest.raises(OSError) as exc:
        report_mod.write_report(folders["ok"], rep)
    assert exc.value.errno == errno.ENOSPC and len(calls) == 2
    assert _tree(rep) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep"]
    calls.clear()
    with pytest.raises(OSError):
        report_mod.write_report(folders["ok"], tmp_path / "new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep"]


def test_compare_under_a_full_disk_writes_nothing(tmp_path, monkeypatch):
    """compare.md fails after compare.json was written: neither appears (no compare.json
    under its final name), no temporary is left, an earlier compare folder is intact."""
    da, db = _folder(tmp_path, "a", _table(40)), _folder(tmp_path, "b", _table(40, seed=1))
    out = tmp_path / "cmp"
    assert main(["compare", str(da), str(db), "--out", str(out)]) == 0
    before = _tree(out)
    calls = _fail_on_call(monkeypatch, compare_mod, "write_text", 1)
    with pytest.raises(OSError):
        compare_mod.write_compare(da, db, out)
    assert _tree(out) == before
    calls.clear()
    with pytest.raises(OSError):
        compare_mod.write_compare(da, db, tmp_path / "cmp2")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b", "cmp"]


# ----------------------------------------------------------------------------- --out
@pytest.mark.parametrize("cmd", ["report", "compare", "replay"])
def test_out_that_is_a_file_is_refused(folders, tmp_path, capsys, cmd):
    """--out naming a regular file: exit 2, one line naming --out, the path and that it is
    a file; the file is untouched and nothing else is written (checked before any work:
    replay runs no draw)."""
    f = tmp_path / "out.txt"
    f.write_text("keep me")
    camp = str(folders["ok"])
    argv = {"report": ["report", camp], "compare": ["compare", camp, camp],
            "replay": ["replay", camp, "--draw", "0"]}[cmd]
    assert main(argv + ["--out", str(f)]) == 2
    line = one_error_line(capsys)
    assert "--out" in line and str(f) in line and "is a file, not a folder" in line
    assert f.read_text() == "keep me" and sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]


def test_out_that_holds_other_files_is_not_replaced(folders, tmp_path, capsys):
    """The output folder is replaced whole, so --out naming the campaign folder itself
    (or any folder holding other files) is refused, and the folder left as it was."""
    camp = edited_copy(folders["ok"], tmp_path / "camp")
    before = _tree(camp)
    assert main(["report", str(camp), "--out", str(camp)]) == 2
    line = one_error_line(capsys)
    assert "--out" in line and "manifest.json" in line and "replaced whole" in line
    assert _tree(camp) == before


# ----------------------------------------------------------------------------- compare
def _table(n=40, seed=0):
    """A synthetic nonlinear-plant draws table (every requirement's column)."""
    rng = np.random.default_rng(seed)
    df = pd.DataFrame({"draw": np.arange(n), "seed": 7, "kye": rng.uniform(22.8, 25.3, n),
                       "status": "ok", "passed": True})
    df["alpha_err_deg"] = rng.uniform(0.1, 0.6, n)
    df["phi_err_deg"] = 0.01
    df["beta_max_deg"] = df["beta_max_after_settle_deg"] = 0.02
    df["max_abs_alpha_deg"] = 5.0
    for s in ("de", "da", "dr"):
        df[f"max_abs_{s}_deg"] = rng.uniform(20.0, 29.0, n)
    for w in ("wx", "wy", "wz"):
        df[f"max_abs_{w}_deg_s"] = 20.0
    for c in ("lmi_resolves", "lmi_fallback_steps", "lmi_uncertified_steps"):
        df[c] = 1
    return df


def _folder(root: Path, name: str, df: pd.DataFrame, study_text: str | None = None) -> Path:
    """A complete campaign folder of ``df`` and a study file (mc_tiny's by default), its
    manifest's identity as the campaign command writes it."""
    from hmc_jax.campaign.folder import identity
    from hmc_jax.study import load
    d = root / name
    d.mkdir()
    (d / "study.toml").write_text(study_text or TINY.read_text())
    ident = identity(load(d / "study.toml"), len(df), 7, "mc", "every_step", 2)
    (d / "manifest.json").write_text(json.dumps({"identity": ident, "status": "complete"}))
    df.to_parquet(d / "draws.parquet", index=False)
    return d


def test_compare_of_different_requirement_sets_says_so(tmp_path, capsys):
    """B bounds the surfaces at 25° instead of 30°: its input requirements (and "all") are
    not compared, compare.json says comparable = false with the differences and the
    warnings, compare.md says so, and the lines that are compared stay."""
    a = _table(40)
    text = TINY.read_text().replace("[mpc]\n", "[mpc]\ndelta_max_deg = 25.0\n")
    da, db = _folder(tmp_path, "a", a), _folder(tmp_path, "b", a.copy(), text)
    assert main(["compare", str(da), str(db), "--out", str(tmp_path / "cmp")]) == 0
    res = strict_json(tmp_path / "cmp" / "compare.json")
    assert res["comparable"] is False
    skipped = {n["name"] for n in res["not_comparable"] if n["kind"] == "requirement"}
    assert skipped == {"input_de", "input_da", "input_dr", "all"}
    compared = {r["requirement"] for r in res["requirements"]}
    assert not compared & skipped and "alpha_tracking" in compared
    keys = {(d["what"], d["key"]) for d in res["differences"]}
    assert {("study", "mpc.delta_max_deg"), ("campaign", "study_sha256"),
            ("requirement", "input_de")} <= keys
    assert any("input_de" in w and "bound 30.0 in A, 25.0 in B" in w for w in res["warnings"])
    # the metric itself (the largest |δ|) means the same in both: still compared
    assert "max_abs_de_deg" in {m["metric"] for m in res["metrics"]}
    md = (tmp_path / "cmp" / "compare.md").read_text()
    assert "Not comparable" in md and "mpc.delta_max_deg" in md
    assert all(ln.count("|") - ln.count("\\|") == ln.count(" | ") + 2
               for ln in md.splitlines() if ln.startswith("| ")), "a cell split by a '|'"


def test_compare_of_another_plant_lists_the_requirements_of_one_side(tmp_path):
    """A nonlinear campaign against a characteristic-plant one: the requirements only the
    nonlinear plant has are "defined in campaign A only", not compared."""
    text = TINY.read_text().replace('plant = "nonlinear"', 'plant = "characteristic"').replace(
        'kyy = { dist = "uniform" }\nkye = { dist = "uniform" }\nkxx = { dist = "uniform" }',
        'initial_alpha_deg = { dist = "uniform", lo = 4.0, hi = 6.0 }')
    da, db = _folder(tmp_path, "a", _table(20)), _folder(tmp_path, "b", _table(20, 1), text)
    res = compare_mod.compare(da, db)
    why = {n["name"]: n["reason"] for n in res["not_comparable"] if n["kind"] == "requirement"}
    assert why["phi_tracking"] == "defined in campaign A only" and "alpha_tracking" not in why
    assert not res["comparable"] and ("study", "sim.plant") in {
        (d["what"], d["key"]) for d in res["differences"]}


def test_compare_of_an_ablation_pair_records_what_differs(tmp_path):
    """Two studies under the same requirements (the identifier method differs): compared
    as usual, no warning, the differing study keys listed."""
    text = TINY.read_text().replace('name = "mc_tiny"', 'name = "mc_tiny_plain"').replace(
        'method = "ago"', 'method = "plain"')
    da, db = _folder(tmp_path, "a", _table(40)), _folder(tmp_path, "b", _table(40), text)
    res = compare_mod.compare(da, db)
    assert res["comparable"] and res["warnings"] == [] and res["not_comparable"] == []
    study_keys = {d["key"] for d in res["differences"] if d["what"] == "study"}
    assert study_keys == {"study.name", "identifier.method"}
    assert {r["requirement"] for r in res["requirements"]} >= {"all", "input_de"}


# ----------------------------------------------------------------------------- JSON
def test_outputs_are_strict_json(folders, tmp_path, capsys):
    """summary.json of a campaign whose metrics are all NaN, compare.json against it (NaN
    medians and p-values): null, never NaN or Infinity."""
    assert main(["report", str(folders["failed"]), "--out", str(tmp_path / "rep")]) == 0
    summ = strict_json(tmp_path / "rep" / "summary.json")
    req = {r["requirement"]: r for r in summ["requirements"]}
    assert req["alpha_tracking"]["worst_value"] is None and req["all"]["passed"] == 0
    assert main(["compare", str(folders["ok"]), str(folders["failed"]),
                 "--out", str(tmp_path / "cmp")]) == 0
    res = strict_json(tmp_path / "cmp" / "compare.json")
    met = {m["metric"]: m for m in res["metrics"]}
    assert met["alpha_err_deg"]["median_b"] is None and met["alpha_err_deg"]["p_value"] is None


def test_replay_json_is_strict_and_a_lost_value_is_not_reproduced(folders, tmp_path,
                                                                   monkeypatch):
    """A replayed row whose metric came out NaN (stored finite): differs by +inf, is not
    reproduced, and replay.json holds null there (the draw's run is stubbed: no compile)."""
    df = pd.read_parquet(folders["ok"] / "draws.parquet")

    def fake_run(study, table, i, seed, batch_size=1, batch_index=0, mates=None):
        row = df.loc[df["draw"] == i].reset_index(drop=True).copy()
        row["alpha_err_deg"] = np.nan
        return row, pd.DataFrame({"t_s": [0.0, 0.01], "alpha_deg": [0.0, 0.1]})

    monkeypatch.setattr(replay_mod, "run_draw", fake_run)
    r = replay_mod.replay(folders["ok"], 2, tmp_path / "r2", figures=False)
    assert not r["reproduced"] and r["max_abs_diff"] == np.inf
    assert r["max_abs_diff_column"] == "alpha_err_deg"
    js = strict_json(tmp_path / "r2" / "replay.json")
    assert js["max_abs_diff"] is None and js["replayed_row"]["alpha_err_deg"] is None


# ----------------------------------------------------------------------------- bad inputs
@pytest.mark.parametrize("damage", ["truncated", "zeroed"])
def test_a_corrupt_trajectory_file_is_named(folders, tmp_path, capsys, damage):
    camp = edited_copy(folders["ok"], tmp_path / "camp")
    f = camp / "trajectories" / "draw-000001.parquet"
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2] if damage == "truncated" else bytes(len(data)))
    assert main(["report", str(camp)]) == 2
    line = one_error_line(capsys)
    assert str(f) in line and "not a readable Parquet table" in line
    assert not (camp / "report").exists()


def test_replay_of_a_draw_outside_the_table(folders, capsys):
    """(Already refused before issue 10; kept with the others: the allowed range named.)"""
    for bad in ("6", "-1"):
        assert main(["replay", str(folders["ok"]), "--draw", bad]) == 2
        line = one_error_line(capsys)
        assert f"--draw = {bad}" in line and "0 to 5" in line


def test_report_of_a_campaign_whose_every_draw_failed(folders, tmp_path):
    """Every draw diverged: the report renders (exit 0) and says so in its verdict, with
    no "nan" in the page."""
    assert main(["report", str(folders["failed"]), "--out", str(tmp_path / "rep")]) == 0
    page = (tmp_path / "rep" / "report.html").read_text()
    verdict = strict_json(tmp_path / "rep" / "summary.json")["verdict"]
    assert verdict.startswith("Every one of the 6 draws failed: none has status ok")
    assert "no draw has a finite value of its metric" in verdict
    assert "Every one of the 6 draws failed" in page
    text = re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", page.split("<body>")[1])
    assert not re.search(r"\bnan\b", text, re.IGNORECASE)


@pytest.mark.parametrize("which", ["one", "constant"])
def test_report_of_one_draw_and_of_constant_columns(folders, tmp_path, which):
    """One draw (its trajectory only in the envelopes, the other stored ones named as left
    out), and every metric constant: the report renders and says what it can't estimate."""
    assert main(["report", str(folders[which]), "--out", str(tmp_path / "rep")]) == 0
    page = (tmp_path / "rep" / "report.html").read_text()
    summ = strict_json(tmp_path / "rep" / "summary.json")
    if which == "one":
        assert "One draw only" in summ["verdict"] and "One draw only" in page
        assert "draw-000001.parquet, draw-000004.parquet" in page
        assert "Envelopes against time of the 1 stored trajectories" in page
    else:
        assert summ["top_sensitivities"] == [] and "Strongest sensitivities" not in page


def test_report_of_an_empty_table_and_of_a_table_without_a_metric(folders, tmp_path, capsys):
    empty = edited_copy(folders["ok"], tmp_path / "empty", lambda df: df.iloc[:0])
    assert main(["report", str(empty)]) == 2
    assert "has no rows" in one_error_line(capsys)
    nophi = edited_copy(folders["ok"], tmp_path / "nophi",
                        lambda df: df.drop(columns=["phi_err_deg"]))
    assert main(["report", str(nophi)]) == 2
    line = one_error_line(capsys)
    assert "phi_err_deg (phi_tracking)" in line and str(nophi / "draws.parquet") in line


@pytest.mark.parametrize("command", ["replay", "compare"])
def test_replay_and_compare_refuse_a_table_without_a_metric(folders, tmp_path, capsys, command):
    """The requirement columns are checked where every reader loads a folder
    (statistics.load_campaign), so replay and compare refuse what report refuses; replay
    used not to check them and would rerun the draw and compare what it could."""
    nophi = edited_copy(folders["ok"], tmp_path / "nophi",
                        lambda df: df.drop(columns=["phi_err_deg"]))
    args = (["replay", str(nophi), "--draw", "1", "--out", str(tmp_path / "out")]
            if command == "replay" else
            ["compare", str(folders["ok"]), str(nophi), "--out", str(tmp_path / "out")])
    assert main(args) == 2
    line = one_error_line(capsys)
    assert "phi_err_deg (phi_tracking)" in line and str(nophi / "draws.parquet") in line
    assert not (tmp_path / "out").exists()
