"""Which LMI path ran: the helper (``hmc_jax.lmi.kernel_path``,
``hmc_jax.loops.settings.lmi_kernel``), what campaigns record of it (``lmi_kernel`` in
draws.parquet and manifest.json), what replay and compare say when two paths differ,
``hmc-jax info`` and the benchmarks' machine block.

Why it matters: the C++ CPU kernel and the pure-JAX iteration agree to rounding per
step, not bitwise over a closed loop (measured on a tiny study with and without
``HMC_JAX_NO_KERNEL=1``: the same statuses, ``lmi_budget_hits`` off by up to 7 of 16,
``phi_err_deg`` by 4.5e-4°), so a replay on the other path cannot promise bitwise
reproduction. The campaign test reads the session's tiny campaign (conftest.py); replay's
run is stubbed and compare's folders are synthetic (no engine compile here).
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import pandas as pd
import pytest
from conftest import TINY, subprocess_env
from test_analysis_faults import _folder, _table

from hmc_jax import study as study_mod
from hmc_jax.analysis import replay as replay_mod
from hmc_jax.campaign import folder
from hmc_jax.cli import main
from hmc_jax.lmi import _kernel, kernel_path
from hmc_jax.loops.settings import engine_config, lmi_kernel

ROOT = Path(__file__).resolve().parents[1]
FFI = {"path": "ffi", "reason": None, "lanes": 4, "isa": "avx2", "key": "0123456789abcdef",
       "library": "/x/track_newton-0123456789abcdef.so", "cache": "/x", "compiler": "c++",
       "flags": ["-O3"]}


def _config(resolve="tracking", ipm=None, track=None, loop=None):
    cfg = engine_config(study_mod.load(TINY), resolve=resolve)
    i = cfg.solver.ipm._replace(**{k: v for k, v in (("kernel", ipm), ("loop", loop)) if v})
    return cfg._replace(solver=cfg.solver._replace(ipm=i),
                        track=cfg.track._replace(kernel=track or cfg.track.kernel))


# ----------------------------------------------------------------------------- the helper
def test_a_jax_setting_runs_pure_jax_and_says_which_setting():
    p = lmi_kernel(_config(ipm="jax", track="jax"))
    assert p["path"] == "jax" and p["label"] == "jax"
    assert "IPMConfig.kernel = 'jax'" in p["reason"] and "TrackConfig.kernel = 'jax'" in p["reason"]
    # every_step takes no tracking step: the solve's setting alone decides
    p = lmi_kernel(_config("every_step", ipm="jax", track="ffi"))
    assert p == {"path": "jax", "reason": "IPMConfig.kernel = 'jax'", "label": "jax"}
    # the kernel runs the while loop only
    p = lmi_kernel(_config("every_step", loop="fori"))
    assert p["path"] == "jax" and "IPMConfig.loop = 'fori'" in p["reason"]


def test_the_kernel_path_names_its_build_and_the_two_iterations_apart(monkeypatch):
    monkeypatch.setattr(kernel_path, "status", lambda: dict(FFI))
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
    p = lmi_kernel(_config())
    assert p == {"path": "ffi", "lanes": 4, "isa": "avx2", "key": "0123456789abcdef",
                 "label": "ffi/avx2x4"}
    p = lmi_kernel(_config(track="jax"))  # the solve in the kernel, the tracking step not
    assert p["path"] == "mixed" and p["label"] == "solve=ffi/avx2x4,track=jax"
    assert p["track"] == {"path": "jax", "reason": "TrackConfig.kernel = 'jax'"}
    # a forward-mode derivative runs the JAX iteration whatever the setting
    d = lmi_kernel(_config(), derivative=True)
    assert d["label"] == "jax" and d["reason"] == kernel_path.DERIVATIVE_REASON


def test_without_the_kernel_auto_runs_jax_and_ffi_cannot_run(monkeypatch):
    monkeypatch.setattr(kernel_path, "status", lambda: {**FFI, "path": "jax",
                                                        "reason": "no C++ compiler on PATH"})
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
    p = lmi_kernel(_config("every_step"))
    assert p["label"] == "jax" and p["reason"] == ("the CPU kernel is not available: no C++ "
                                                   "compiler on PATH")
    p = lmi_kernel(_config("every_step", ipm="ffi"))
    assert p["path"] == "unavailable" and p["reason"].startswith("IPMConfig.kernel = 'ffi'")
    monkeypatch.setattr(kernel_path, "status", lambda: dict(FFI))
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")  # auto: the CPU only
    p = lmi_kernel(_config("every_step"))
    assert p["label"] == "jax" and "backend is 'gpu'" in p["reason"]


def test_hmc_jax_no_kernel_runs_jax_and_says_so():
    """In a process with HMC_JAX_NO_KERNEL=1: the engine's path and ``hmc-jax info``."""
    code = ("import json; from hmc_jax import study; from hmc_jax.loops.settings import "
            "engine_config, lmi_kernel; print(json.dumps(lmi_kernel(engine_config("
            f"study.load({str(TINY)!r})))))")
    env = subprocess_env(HMC_JAX_NO_KERNEL="1")
    p = json.loads(subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                                  text=True, check=True).stdout)
    assert p["path"] == "jax" and p["label"] == "jax"
    assert "HMC_JAX_NO_KERNEL is set" in p["reason"]
    done = subprocess.run([sys.executable, "-m", "hmc_jax.cli", "info", "--json"], env=env,
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    res = json.loads(done.stdout)
    assert res["lmi_kernel"]["path"] == "jax"
    assert "HMC_JAX_NO_KERNEL" in res["lmi_kernel"]["reason"]
    assert res["engine_lmi_kernel"]["label"] == "jax"
    assert res["environment"]["HMC_JAX_NO_KERNEL"] == "1"


def test_the_manifest_summary_of_the_rows_paths():
    d = {"path": "ffi", "lanes": 4, "isa": "avx2", "key": "k", "label": "ffi/avx2x4"}
    one = pd.DataFrame({folder.KERNEL_COLUMN: ["ffi/avx2x4"] * 3})
    assert folder.kernel_summary(folder.kernel_labels(one), [d, dict(d)]) == {
        **d, "labels": ["ffi/avx2x4"]}
    old = pd.DataFrame({"draw": [0, 1]})  # a chunk written before the column existed
    s = folder.kernel_summary(folder.kernel_labels(one, old), [d])
    assert s["path"] == "several" and s["labels"] == ["ffi/avx2x4", "unknown"]
    assert folder.kernel_labels(old) == ["unknown"]
    assert kernel_path.label(None) == "unknown"


# ----------------------------------------------------------------------------- campaign
def test_campaign_rows_and_manifest_record_the_path(tiny_campaign):
    out, df = tiny_campaign
    want = lmi_kernel(engine_config(study_mod.load(TINY)))
    assert (df[folder.KERNEL_COLUMN] == want["label"]).all()
    man = json.loads((out / "manifest.json").read_text())
    top = man["lmi_kernel"]
    assert top["labels"] == [want["label"]] and top["path"] == want["path"]
    if want["path"] == "ffi":
        assert top["lanes"] == want["lanes"] and top["isa"] == want["isa"] and top["key"]
    else:
        assert top["reason"]
    # the session's tiny campaign may have been resumed by other tests (runs without
    # chunks): every run that ran chunks says which path each ran on
    ran = [r for r in man["runs"] if r["chunks"]]
    assert ran, man["runs"]
    for run in ran:
        assert {c["lmi_kernel"] for c in run["chunks"]} == {want["label"]}
        assert [k["label"] for k in run["lmi_kernel"]] == [want["label"]]


def test_a_worker_on_another_path_is_recorded_per_chunk(tiny_campaign, tmp_path,
                                                        monkeypatch):
    """Each chunk's path is the one its worker reported with its result: a worker that
    ran another path (stubbed here: an in-process executor relabelling chunk 2..3 as a
    worker without the kernel would return it) shows in its rows, its chunk record and
    the manifest's set of paths, the others keep the driver's."""
    from hmc_jax.campaign import executors, plan
    from hmc_jax.campaign.run import run_campaign
    now = lmi_kernel(engine_config(study_mod.load(TINY)))
    other = _other(now["label"])
    theirs = ({"path": "jax", "reason": "HMC_JAX_NO_KERNEL is set", "label": "jax"}
              if other == "jax" else {**FFI, "label": other})

    class Workers(executors.InProcess):
        name = "stub-workers"

        def map(self, tasks):
            for t in tasks:
                res = plan.run_chunk_task(**t)
                if t["ids"][0] == 2:
                    res.update(lmi_kernel=theirs, pid=-1,
                               rows=res["rows"].assign(**{folder.KERNEL_COLUMN: other}))
                yield res

    monkeypatch.setattr(executors, "executor", lambda *a, **k: Workers())
    out = tmp_path / "c"
    run_campaign(TINY, out, progress=False)
    df = pd.read_parquet(out / "draws.parquet")
    assert df[folder.KERNEL_COLUMN].tolist() == [now["label"]] * 2 + [other] * 2 + \
        [now["label"]] * 2
    man = json.loads((out / "manifest.json").read_text())
    run = man["runs"][-1]
    assert [c["lmi_kernel"] for c in run["chunks"]] == [now["label"], other, now["label"]]
    assert run["lmi_kernel"] == [now, theirs]
    top = man["lmi_kernel"]
    assert top["path"] == "several" and top["labels"] == sorted([now["label"], other])
    assert top["seen"] == [now, theirs]


# ----------------------------------------------------------------------------- replay
def _other(label: str) -> str:
    return "jax" if label.startswith("ffi/") else "ffi/avx2x4"


@pytest.fixture()
def replay_copy(tiny_campaign, tmp_path, monkeypatch):
    """A copy of the tiny campaign whose replay is stubbed: the stored row and the
    stored trajectory of draw 4 come back (as a same-path replay would give them)."""
    src, df = tiny_campaign
    camp = tmp_path / "camp"
    shutil.copytree(src, camp, ignore=shutil.ignore_patterns("report", "compare", "replay",
                                                             ".lock"))
    traj = pd.read_parquet(camp / "trajectories" / "draw-000004.parquet")

    def fake_run(study, table, i, seed, batch_size=1, batch_index=0, mates=None):
        row = df.loc[df["draw"] == i].drop(columns=folder.KERNEL_COLUMN)
        return row.reset_index(drop=True), traj

    monkeypatch.setattr(replay_mod, "run_draw", fake_run)
    return camp, df


def _edit_table(camp: Path, edit) -> None:
    df = pd.read_parquet(camp / "draws.parquet")
    edit(df).to_parquet(camp / "draws.parquet", index=False)


def _now() -> str:
    """This process's path for the tiny study's replay."""
    from hmc_jax.campaign.chunks import replay_kernel
    return replay_kernel(study_mod.load(TINY))["label"]


def test_replay_of_a_row_from_another_path_says_so(replay_copy, tmp_path, capsys):
    camp, df = replay_copy
    now = _now()
    stored = _other(now)
    _edit_table(camp, lambda t: t.assign(**{folder.KERNEL_COLUMN: stored}))
    assert main(["replay", str(camp), "--draw", "4", "--out", str(tmp_path / "r")]) == 0
    err = capsys.readouterr().err
    words = {"jax": "pure JAX", "ffi/avx2x4": "the CPU kernel (ffi/avx2x4)"}
    line = next(ln for ln in err.splitlines() if ln.startswith("draw 4: this draw ran with"))
    assert line.startswith(f"draw 4: this draw ran with {words.get(stored)}; this replay runs ")
    assert line.endswith(": expect differences at rounding level that closed-loop decisions "
                         "can amplify")
    if now.startswith("ffi/"):
        assert line.split("; ")[1].startswith(f"this replay runs the CPU kernel ({now}):")
    else:  # pure JAX, with the reason
        assert line.split("; ")[1].startswith("this replay runs pure JAX (")
    r = json.loads((tmp_path / "r" / "replay.json").read_text())
    assert r["lmi_kernel_stored"] == stored and r["lmi_kernel_replayed"] == now
    assert r["lmi_kernel_note"] and r["lmi_kernel_note"] in line


def test_replay_on_the_same_path_or_of_an_old_row_says_nothing(replay_copy, tmp_path, capsys):
    camp, df = replay_copy
    _edit_table(camp, lambda t: t.assign(**{folder.KERNEL_COLUMN: _now()}))
    assert main(["replay", str(camp), "--draw", "4", "--out", str(tmp_path / "same")]) == 0
    err = capsys.readouterr().err
    assert "this draw ran with" not in err and ": reproduced;" in err
    r = json.loads((tmp_path / "same" / "replay.json").read_text())
    assert r["lmi_kernel_note"] is None and r["lmi_kernel_stored"] == r["lmi_kernel_replayed"]
    _edit_table(camp, lambda t: t.drop(columns=folder.KERNEL_COLUMN))  # an older folder
    assert main(["replay", str(camp), "--draw", "4", "--out", str(tmp_path / "old")]) == 0
    assert "this draw ran with" not in capsys.readouterr().err
    r = json.loads((tmp_path / "old" / "replay.json").read_text())
    assert r["lmi_kernel_stored"] is None and r["lmi_kernel_note"] is None


def test_replay_notes_another_build_of_the_kernel():
    now = {"path": "ffi", "lanes": 4, "isa": "avx2", "key": "bbbb", "label": "ffi/avx2x4"}
    built = {**now, "key": "aaaa", "labels": ["ffi/avx2x4"]}
    note = replay_mod.kernel_note("ffi/avx2x4", now, built)
    assert note.startswith("this draw ran with another build of the CPU kernel (ffi/avx2x4, "
                           "key aaaa) than this replay's (key bbbb)")
    assert replay_mod.kernel_note("ffi/avx2x4", now, {**built, "key": "bbbb"}) is None


# ----------------------------------------------------------------------------- compare
def test_compare_of_two_paths_says_so(tmp_path, capsys):
    a, b = _table(30), _table(30)
    a[folder.KERNEL_COLUMN], b[folder.KERNEL_COLUMN] = "ffi/avx2x4", "jax"
    da, db = _folder(tmp_path, "a", a), _folder(tmp_path, "b", b)
    assert main(["compare", str(da), str(db), "--out", str(tmp_path / "cmp")]) == 0
    line = ("the LMI path differs: A ran ffi/avx2x4, B ran jax (the C++ CPU kernel and pure "
            "JAX agree to rounding per step, which closed-loop decisions can amplify: part "
            "of a difference between A and B may be the path's)")
    assert f"hmc-jax: warning: {line}" in capsys.readouterr().err.splitlines()
    res = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    assert res["lmi_kernel"] == {"a": ["ffi/avx2x4"], "b": ["jax"], "differs": True}
    assert line in res["warnings"] and res["comparable"]
    assert {"what": "campaign", "key": "lmi_kernel", "a": ["ffi/avx2x4"], "b": ["jax"]} in \
        res["differences"]
    assert f"- {line}" in (tmp_path / "cmp" / "compare.md").read_text()


def test_compare_on_one_path_or_with_an_old_folder_says_nothing(tmp_path, capsys):
    a, b = _table(30), _table(30)
    a[folder.KERNEL_COLUMN] = b[folder.KERNEL_COLUMN] = "jax"
    da, db = _folder(tmp_path, "a", a), _folder(tmp_path, "b", b)
    assert main(["compare", str(da), str(db), "--out", str(tmp_path / "same")]) == 0
    old = _folder(tmp_path, "old", _table(30))  # written before the column existed
    assert main(["compare", str(old), str(db), "--out", str(tmp_path / "old-cmp")]) == 0
    assert "LMI path" not in capsys.readouterr().err
    res = json.loads((tmp_path / "old-cmp" / "compare.json").read_text())
    assert res["lmi_kernel"] == {"a": ["unknown"], "b": ["jax"], "differs": False}
    assert res["warnings"] == []


# ----------------------------------------------------------------------------- info
def test_info_says_versions_cpu_and_kernel(capsys):
    from hmc_jax.machine import cpu
    assert main(["info"]) == 0
    out = capsys.readouterr().out
    st = kernel_path.status()
    assert f"jax {jax.__version__}" in out and "hmc_jax 0.1.0" in out and "x64 on" in out
    c = cpu()
    assert f"CPU: {c['model']}, widest vector ISA {c['isa']}, {c['cores']} cores" in out
    assert ("LMI kernel: ffi (C++ through jax.ffi)" if st["path"] == "ffi" else
            f"LMI kernel: not used, pure JAX ({st['reason']})") in out
    assert "JAX compilation cache: " in out and "engine's LMI path (default settings): " in out
    assert main(["info", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    for name in ("hmc_jax", "python", "jax", "jaxlib", "numpy", "scipy", "cvxpy"):
        assert res["versions"][name], name
    assert res["jax"]["x64"] is True and res["jax"]["default_backend"] == jax.default_backend()
    assert res["cpu"] == c and res["lmi_kernel"]["path"] == st["path"]
    assert res["lmi_kernel"]["key"] == st["key"]
    # the session's persistent cache (conftest.py) is on in this process
    assert res["compilation_cache"]["dir"] == jax.config.jax_compilation_cache_dir


def test_build_kernel_exit_codes(monkeypatch, capsys):
    """Exit 0 with the state when the kernel is built, 1 with the reason when it is not
    or when there is no build entry point (``_kernel.build`` stubbed: no compile here)."""
    calls = []
    monkeypatch.setattr(_kernel, "build", lambda force=False: calls.append(force) or dict(FFI),
                        raising=False)
    assert main(["info", "--build-kernel"]) == 0 and calls == [True]
    assert "LMI kernel: ffi (C++ through jax.ffi), 4 lanes, built for avx2, key " \
           "0123456789abcdef" in capsys.readouterr().out
    failed = {**FFI, "path": "jax", "reason": "RuntimeError: c++ failed: no such file"}
    monkeypatch.setattr(_kernel, "build", lambda force=False: failed, raising=False)
    assert main(["info", "--build-kernel", "--json"]) == 1
    cap = capsys.readouterr()
    assert json.loads(cap.out)["reason"] == failed["reason"]
    assert ("hmc-jax: error: the CPU kernel was not built: RuntimeError: c++ failed: no such "
            "file") in cap.err.splitlines()
    monkeypatch.delattr(_kernel, "build", raising=False)
    assert main(["info", "--build-kernel"]) == 1
    assert "no build() entry point" in capsys.readouterr().err


# ----------------------------------------------------------------------------- benchmarks
def test_every_benchmark_result_carries_the_machine_block():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import _machine
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    m = _machine.info()
    assert set(m["lmi_kernel"]) >= {"path", "lanes", "isa", "key"}
    assert m["cpu"]["isa"] and m["cpu"]["model"]
    writers = [p for p in sorted((ROOT / "benchmarks").glob("*.py"))
               if "--json" in p.read_text()]
    assert len(writers) >= 9
    missing = [p.name for p in writers if "_machine.info()" not in p.read_text()]
    assert not missing, f"benchmarks writing JSON without the machine block: {missing}"
