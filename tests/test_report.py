"""Replay and report of a campaign folder (the tiny 6-draw campaign of conftest.py), and
the report's figure rules on synthetic tables (no campaign needed)."""
from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import subprocess_env

from hmc_jax.analysis import statistics as analysis
from hmc_jax.analysis import report
from hmc_jax.analysis.plots import axis_limits, off_scale_note
from hmc_jax.cli import main

TINY = Path(__file__).parent / "data" / "mc_tiny.toml"
# The first test to ask for the session's tiny campaign pays its compiles (the campaign
# and the record-mode trajectories, 2-3 minutes each on a loaded 2-core machine) before
# its own replay compile: measured over the default 600 s limit when run alone.
pytestmark = pytest.mark.timeout(1800)


def test_replay_reproduces_the_row(tiny_campaign, tmp_path, capsys):
    """Draw 3 (second position of its chunk) rerun from the folder alone: every
    numeric metric of its row to 1e-9, its status, and its figures written."""
    out, df = tiny_campaign
    rc = main(["replay", str(out), "--draw", "3", "--out", str(tmp_path / "r3")])
    assert rc == 0, capsys.readouterr().err
    r = json.loads((tmp_path / "r3" / "replay.json").read_text())
    assert r["reproduced"] and r["max_abs_diff"] <= 1e-9
    assert r["batch_size"] == 2 and r["batch_index"] == 1
    row = df.loc[df["draw"] == 3].iloc[0]
    assert r["replayed_row"]["alpha_err_deg"] == pytest.approx(row["alpha_err_deg"], abs=1e-9)
    traj = pd.read_parquet(tmp_path / "r3" / "trajectory.parquet")
    assert len(traj) == int(round(1.5 / 0.01))
    assert r["figures"] and all((tmp_path / "r3" / f).exists() for f in r["figures"])


def test_replay_bad_draw_index(tiny_campaign, capsys):
    out, _ = tiny_campaign
    assert main(["replay", str(out), "--draw", "6"]) == 2
    assert "--draw = 6" in capsys.readouterr().err


def test_report_files_and_figures(tiny_campaign, tmp_path):
    out, df = tiny_campaign
    assert main(["report", str(out), "--out", str(tmp_path / "rep")]) == 0
    page = (tmp_path / "rep" / "report.html").read_text()
    summ = json.loads((tmp_path / "rep" / "summary.json").read_text())
    md = (tmp_path / "rep" / "report.md").read_text()
    # every figure is embedded (offline) and named in the summary
    assert page.count("data:image/png;base64,") == len(summ["figures"]) >= 5
    assert "envelopes" in summ["figures"] and "http" not in page.split("<body>")[1]
    # the requirement table matches the Parquet rows
    req = {r["requirement"]: r for r in summ["requirements"]}
    assert req["all"]["draws"] == 6
    assert req["all"]["passed"] == int(analysis.requirement_flags(df, analysis.load_campaign(out)[1])["all"].sum())
    assert "Requirements" in md and summ["verdict"].split(" ")[0] == str(req["all"]["passed"])
    # every figure has a caption in words, none is an internal id (dist_alpha_tracking, ...)
    caps = re.findall(r"<figcaption>(.*?)</figcaption>", page)
    assert len(caps) == len(summ["figures"])
    assert not set(caps) & set(summ["figures"]) and all(len(c) > 40 for c in caps)
    assert not any(re.fullmatch(r"[a-z_0-9]+", c) for c in caps)
    assert "|α − αc| ≤ 0.5° after 1 s" in caps[summ["figures"].index("dist_alpha_tracking")]
    # mc_tiny holds f1, f2, g at the prior: the section says it is the prior's mismatch
    assert "prior (held, not identified) − true" in page and "Identification:" not in page
    assert all(r["what"] == "prior (held, not identified) − true"
               for r in summ["identification"])


def test_report_refuses_an_incomplete_campaign(tiny_campaign, tmp_path, capsys):
    out, _ = tiny_campaign
    part = tmp_path / "part"
    shutil.copytree(out, part)
    (part / "draws.parquet").unlink()
    sorted((part / "chunks").glob("*.parquet"))[-1].unlink()
    man = json.loads((part / "manifest.json").read_text())
    man["status"] = "running"
    (part / "manifest.json").write_text(json.dumps(man))
    assert main(["report", str(part)]) == 2
    err = capsys.readouterr().err
    assert "incomplete: 4 of 6 draws" in err
    assert not (part / "report").exists()


def test_report_of_a_folder_that_is_no_campaign(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    assert "not a campaign folder" in capsys.readouterr().err


@pytest.mark.timeout(900)
def test_explore_notebook_runs_top_to_bottom(tiny_campaign, tmp_path, monkeypatch):
    """notebooks/explore_dispersions.ipynb on the tiny campaign (outputs are stripped
    in the repository; executed here in a fresh kernel)."""
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    out, _ = tiny_campaign
    root = Path(__file__).resolve().parents[1]
    nb = nbformat.read(root / "notebooks" / "explore_dispersions.ipynb", as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code")
    camp = tmp_path / "camp"
    shutil.copytree(out, camp)
    monkeypatch.setenv("HMC_CAMPAIGN", str(camp))
    monkeypatch.setenv("PYTHONPATH", subprocess_env()["PYTHONPATH"])
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}}).execute()
    text = "".join(o.get("text", "") for c in nb.cells for o in c.get("outputs", []))
    assert "reproduced=True" in text


def test_report_renders_in_headless_chromium(tiny_campaign, tmp_path):
    """report.html opened by Chromium (headless, offline): every embedded figure
    decodes to a non-empty image and every section table is in the rendered DOM."""
    import subprocess
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("no chromium on PATH (.ci/run installs Debian's chromium package)")
    out, _ = tiny_campaign
    assert main(["report", str(out), "--out", str(tmp_path / "rep")]) == 0
    page = (tmp_path / "rep" / "report.html").read_text()
    probe = ("<script>window.addEventListener('load',()=>{const im=[...document.images];"
             "const ok=im.filter(i=>i.complete&&i.naturalWidth>0).length;"
             "document.title='figures '+ok+'/'+im.length+' tables '+"
             "document.querySelectorAll('table').length;});</script>")
    (tmp_path / "probe.html").write_text(page.replace("</body>", probe + "</body>"))
    # a screenshot of the whole page (a tall window) to look at: tmp_path/report.png
    shot = tmp_path / "report.png"
    res = subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu",
                          "--hide-scrollbars", "--virtual-time-budget=10000",
                          "--window-size=1200,12000", f"--screenshot={shot}",
                          (tmp_path / "rep" / "report.html").as_uri()],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and shot.stat().st_size > 10000, res.stderr[-2000:]
    res = subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu",
                          "--virtual-time-budget=10000", "--dump-dom",
                          (tmp_path / "probe.html").as_uri()],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    n = page.count("data:image/png;base64,")
    m = re.search(r"<title>figures (\d+)/(\d+) tables (\d+)</title>", res.stdout)
    assert m, res.stdout[:500]
    assert int(m.group(1)) == int(m.group(2)) == n >= 5
    assert int(m.group(3)) >= 5


def test_axis_follows_the_data_not_the_bound():
    """Tracking errors at 0.1° with the 0.5° bound: the axis ends near 0.1 and the bound
    is named as off scale; a bound within the data's reach is drawn."""
    x = 0.1 + 0.002 * np.linspace(-1, 1, 24)
    lo, hi, on = axis_limits(x, (0.5,))
    assert not on and lo <= x.min() and x.max() <= hi < 0.12
    assert off_scale_note(0.5, x) == "bound 0.5 (off scale, 4.9x the largest value)"
    assert off_scale_note(0.5, np.full(3, 0.01)) == "bound 0.5 (off scale, 50x the largest value)"
    lo, hi, on = axis_limits(np.linspace(0.1, 0.4, 24), (0.5,))
    assert on and lo < 0.1 and 0.5 < hi < 0.6
    # a constant column: the value centred on an axis a quarter of it wide
    lo, hi, on = axis_limits(np.full(6, 0.1), (0.5,))
    assert not on and lo < 0.1 < hi < 0.12 and 0.1 - lo == pytest.approx(hi - 0.1)
    assert axis_limits(np.full(6, 25.0), (30.0,))[2]          # 30 within 25 + 25/4·2
    assert axis_limits(np.zeros(4))[:2] == pytest.approx((-0.55, 0.55))
    assert axis_limits(np.array([np.nan, np.inf])) is None


def test_distribution_figures_of_constant_and_nan_columns():
    """One column constant, one all NaN (a plant channel nobody simulated, or every draw
    diverged): figures and captions, no crash; the caption names the requirement."""
    from hmc_jax.study import load
    st = load(TINY)
    n = 6
    df = pd.DataFrame({"alpha_err_deg": np.full(n, 0.1), "max_abs_de_deg": np.full(n, np.nan),
                       "max_abs_wy_deg_s": np.linspace(20, 30, n)})
    figs = report.fig_distributions(df, st)
    assert list(figs) == ["dist_alpha_tracking", "dist_input_de", "dist_rate_wy"]
    cap = figs["dist_alpha_tracking"].caption
    assert "|α − αc| ≤ 0.5° after 1 s" in cap and "off scale, 5x the largest value" in cap
    assert "(0 finite)" in figs["dist_input_de"].caption
    assert "no finite value" in figs["dist_input_de"].caption
    assert all(len(f.png) > 1000 for f in figs.values())


def _synthetic_trajectories(study, duration_s, n=5, dt=0.01):
    """``n`` trajectories of every column the envelopes of ``study`` draw: a decaying
    transient of a random size on each signal (its reference 0)."""
    from hmc_jax.study.requirements import requirements
    t = np.arange(0.0, duration_s, dt)
    cols = dict.fromkeys(c for r in requirements(study) for c in (r.signal, r.reference) if c)
    rng = np.random.default_rng(0)
    return [pd.DataFrame({"t_s": t, **{c: rng.uniform(2, 4) * np.exp(-t / 0.3) for c in cols}})
            for _ in range(n)]


def test_envelopes_zoom_on_the_first_seconds_of_a_long_run():
    """A 20 s run: a second column of panels showing [0, ENVELOPE_ZOOM_S] on each row's y
    axis, drawing what the whole-run panel draws, and the caption says so; a 1.5 s run
    (shorter than twice the window): one column, and the caption says why."""
    import matplotlib.pyplot as plt

    from hmc_jax.study import load
    st = load(TINY)
    n_rows = len(report.envelope_signals(st))
    long = _synthetic_trajectories(st, 20.0)
    fig = report.envelope_figure(long, st)
    axs = np.array(fig.axes).reshape(n_rows, 2)
    assert report.envelope_zoom_s(long[0]["t_s"]) == report.ENVELOPE_ZOOM_S == 3.0
    for whole, zoom in axs:
        assert zoom.get_xlim() == pytest.approx((0.0, 3.0))
        assert whole.get_xlim()[1] >= 19.9
        assert zoom.get_ylim() == pytest.approx(whole.get_ylim())
        # the same median, bands, green bands and bound lines in both
        assert (len(zoom.lines), len(zoom.collections)) == (len(whole.lines),
                                                           len(whole.collections))
    assert "Right column: the first 3 s" in report.envelope_caption(long)
    plt.close(fig)
    short = _synthetic_trajectories(st, 1.5)
    fig = report.envelope_figure(short, st)
    assert len(fig.axes) == n_rows
    assert "One column: the run (1.5 s) is shorter" in report.envelope_caption(short)
    assert "Right column" not in report.envelope_caption(short)
    plt.close(fig)
    assert report.fig_envelopes([], st) is None and report.envelope_figure([], st) is None
