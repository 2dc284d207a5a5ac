"""`hmc-jax run` on bad study files: exit code 2, a message naming the key and what is
allowed, and no output folder written (issue: "Bad input")."""
from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hmc_jax import study as study_mod
from hmc_jax.cli import main
from hmc_jax.errors import StudyError

CASE1 = Path(__file__).resolve().parents[1] / "studies" / "paper" / "case1.toml"

# (description, TOML text appended/replaced, words the message must contain)
BAD = [
    ("unknown key", "[sim]\nplant = 'characteristic'\nspeed = 3\n", ["sim", "speed", "allowed keys"]),
    ("wrong type", "[mpc]\ngamma = 'large'\n", ["mpc.gamma", "'large'", "number"]),
    ("inverted range", "[model.alpha]\nf1_range = [2.1, 1.9]\n",
     ["model.alpha.f1_range", "inverted"]),
    ("non-positive sample time", "[sim]\nplant = 'characteristic'\ndt_s = 0.0\n",
     ["sim.dt_s", "> 0"]),
    ("negative sample time", "[sim]\nplant = 'characteristic'\ndt_s = -0.01\n",
     ["sim.dt_s", "> 0"]),
    ("umax <= 0", "[mpc]\ndelta_max_deg = 0.0\n", ["mpc.delta_max_deg", "> 0"]),
    ("command outside the angle bound",
     "[command]\nalpha_deg = 12.0\n", ["command.alpha_deg", "infeasible", "angle_max_deg"]),
    ("NaN", "[sim]\nplant = 'characteristic'\nduration_s = nan\n", ["sim.duration_s", "finite"]),
    ("wrong sign of a damping coefficient", "[aero]\nkyy = 0.2\n", ["aero.kyy", "negative"]),
    ("not TOML", "[sim\n", ["not valid TOML"]),
    # issue 8: the tracking keys
    ("iterations_per_step < 1", "[lmi]\niterations_per_step = 0\n",
     ["lmi.iterations_per_step", ">= 1"]),
    ("iterations_per_step not an integer", "[lmi]\niterations_per_step = 1.5\n",
     ["lmi.iterations_per_step", "integer"]),
    ("resolve not one of the three", "[lmi]\nresolve = 'sometimes'\n",
     ["lmi.resolve", "'sometimes'", "every_step", "cached", "tracking"]),
    ("gap_target = 0", "[lmi]\ngap_target = 0.0\n", ["lmi.gap_target", "> 0"]),
    ("gap_target = 1", "[lmi]\ngap_target = 1.0\n", ["lmi.gap_target", "< 1"]),
    # issue 10: a top-level table is named (was ": unknown key 'nonsense'")
    ("unknown table", "[nonsense]\nx = 1\n", ["[nonsense]: unknown table", "allowed tables"]),
    ("key outside any table", "x = 1\n[sim]\nplant = 'characteristic'\n",
     ["x = 1", "outside any table", "allowed tables"]),
    # issue 10: no step left after settling (was: every "after settling" metric 0 or None)
    ("settle window leaves no step",
     "[sim]\nplant = 'characteristic'\nduration_s = 1.5\nsettle_s = 1.499\n"
     "[identifier]\nwindow = 20\n", ["sim.settle_s = 1.499", "at most 1.49"]),
    ("settle_s = duration_s", "[sim]\nplant = 'characteristic'\nsettle_s = 20.0\n",
     ["sim.settle_s = 20.0", "at most 19.99"]),
    ("zero steps", "[sim]\nplant = 'characteristic'\nduration_s = 0.004\n",
     ["sim.duration_s = 0.004", "no control step"]),
    # found by tests/test_generated_bad_input.py (sim.dt_s scaled): the window's length in
    # seconds is window × dt_s, so the message names dt_s as well as the other two keys
    ("identification window longer than the run",
     "[sim]\nplant = 'characteristic'\nduration_s = 0.14\ndt_s = 0.02\nsettle_s = 0.05\n"
     "[identifier]\nwindow = 8\n",
     ["identifier.window = 8", "sim.dt_s = 0.02", "0.16 s", "sim.duration_s = 0.14"]),
    # issue 10: values that loaded but later gave a traceback or a wrong folder
    ("boolean for a number", "[mpc]\ngamma = true\n", ["mpc.gamma = True", "number"]),
    ("boolean for an integer", "[identifier]\nwindow = true\n",
     ["identifier.window = True", "integer"]),
    ("integer too large for a float", "[mpc]\ngamma = 1" + "0" * 400 + "\n",
     ["mpc.gamma = 1000", "...", "1e+15"]),
    ("number too large", "[disturbance]\npitch_rad_s2 = 1e300\n",
     ["disturbance.pitch_rad_s2 = 1e+300", "1e+15"]),
    ("inf inside a list", "[mpc]\nq_weights = [1.0, inf, 1.0]\n",
     ["mpc.q_weights[1] = inf", "finite"]),
    ("noise seed beyond 32 bits", "[noise]\nseed = 4294967296\n",
     ["noise.seed = 4294967296", "<= 4294967295"]),
    ("study name with a path separator", "[study]\nname = '../elsewhere'\n",
     ["study.name = '../elsewhere'", "folder name"]),
    ("empty study name", "[study]\nname = ''\n", ["study.name = ''", "folder name"]),
    ("study name '..'", "[study]\nname = '..'\n", ["study.name = '..'", "folder name"]),
    ("description too long", "[study]\ndescription = '" + "x" * 5000 + "'\n",
     ["study.description", "5000 characters", "at most 4096"]),
    ("table for a number", "[mpc]\ngamma = { a = 1 }\n", ["mpc.gamma = {'a': 1}", "number"]),
]


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


def _minimal(extra: str) -> str:
    # Each case is a self-contained small study so one table appears only once.
    return extra if "[sim" in extra else "[sim]\nplant = 'characteristic'\n" + extra


@pytest.mark.parametrize("desc,text,words", BAD, ids=[b[0] for b in BAD])
def test_bad_study_exits_2_and_writes_nothing(tmp_path, capsys, desc, text, words):
    path = _write(tmp_path, _minimal(text))
    out = tmp_path / "out"
    rc = main(["run", str(path), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2, err
    for w in words:
        assert w in err, (w, err)
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["bad.toml"]  # no temp folder left


@pytest.mark.parametrize("desc,text,words", BAD[:3], ids=[b[0] for b in BAD[:3]])
def test_python_api_raises_valueerror_with_same_message(tmp_path, desc, text, words):
    path = _write(tmp_path, _minimal(text))
    with pytest.raises(ValueError) as ei:
        study_mod.load(path)
    assert isinstance(ei.value, StudyError)
    for w in words:
        assert w in str(ei.value)


def _run_bytes(tmp_path, capsys, data: bytes):
    path = tmp_path / "bad.toml"
    path.write_bytes(data)
    out = tmp_path / "out"
    rc = main(["run", str(path), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert not out.exists()
    return rc, err


# (description, file bytes, byte offset of the first invalid byte)
NOT_UTF8 = [
    ("UTF-16", "[sim]\nplant = 'characteristic'\n".encode("utf-16"), 0),
    ("latin-1", "[study]\ndescription = 'caf\u00e9'\n".encode("latin-1"), 26),
    ("binary", bytes(range(128, 256)), 0),
]


@pytest.mark.parametrize("desc,data,offset", NOT_UTF8, ids=[c[0] for c in NOT_UTF8])
def test_not_utf8_exit_2_naming_the_byte(tmp_path, capsys, desc, data, offset):
    """Issue 10: was a UnicodeDecodeError traceback."""
    rc, err = _run_bytes(tmp_path, capsys, data)
    assert rc == 2, err
    assert err.startswith("hmc-jax: error: ") and err.count("\n") == 1, err
    assert "bad.toml" in err and "not UTF-8 text" in err and f"byte {offset} " in err, err


def test_utf8_bom_is_accepted(tmp_path, capsys):
    """Issue 10: a leading BOM was "Invalid statement"; now the file reads as without it
    (the error below is the study's own, not a TOML one)."""
    rc, err = _run_bytes(tmp_path, capsys, b"\xef\xbb\xbf[sim]\nplant = 'characteristic'\n"
                                           b"dt_s = 0\n")
    assert rc == 2 and "sim.dt_s = 0" in err and "TOML" not in err, err
    bom = tmp_path / "case1.toml"
    bom.write_bytes(b"\xef\xbb\xbf" + CASE1.read_bytes())
    assert study_mod.load(bom) == study_mod.load(CASE1)


def test_directory_is_not_a_study(tmp_path, capsys):
    """Issue 10: was "not found"."""
    rc = main(["run", str(tmp_path), "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "is a directory, not a study file" in err and "not found" not in err
    assert not (tmp_path / "o").exists()


def _engine_steps(n, dt, settle):
    # hmc_jax.loops.settings.engine_config: settle_step; engine.py: after = k >= settle_step
    return {k for k in range(n) if k >= int(np.ceil(settle / dt - 1e-9))}


def _reference_steps(n, dt, settle):
    # reference.simulate: t = np.arange(n) * dt; metrics.compute: t_s >= settle_s
    return set(np.flatnonzero(np.arange(n) * dt >= settle).tolist())


@pytest.mark.parametrize("duration,dt", [(1.5, 0.01), (20.0, 0.01), (1.0, 0.1), (0.7, 0.003),
                                         (3.0, 1 / 30), (12.345, 0.0123), (9.0, 0.999)])
def test_largest_settle_leaves_one_step_under_both_definitions(duration, dt):
    """sim.max_settle_s is allowed and measures a step in both loops; the next float up
    is refused, and leaves none in the reference metrics."""
    sim = {"plant": "characteristic", "duration_s": duration, "dt_s": dt, "settle_s": 0.0}
    st = study_mod.from_dict({"sim": sim, "identifier": {"window": 8}})
    n, top = st.n_steps, st.sim.max_settle_s
    ok = study_mod.from_dict({"sim": {**sim, "settle_s": top}, "identifier": {"window": 8}})
    assert ok.sim.settle_s == top
    assert n - 1 in _engine_steps(n, dt, top) & _reference_steps(n, dt, top)
    above = math.nextafter(top, math.inf)
    assert not _reference_steps(n, dt, above)
    with pytest.raises(StudyError, match=rf"sim.settle_s = .*must be at most {top!r}$"):
        study_mod.from_dict({"sim": {**sim, "settle_s": above}, "identifier": {"window": 8}})


def test_missing_file_exit_2(tmp_path, capsys):
    rc = main(["run", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "o")])
    assert rc == 2
    assert "not found" in capsys.readouterr().err


def test_second_bad_study_prevents_running_the_first(tmp_path, capsys):
    bad = _write(tmp_path, "[sim]\ndt_s = 0\n")
    out = tmp_path / "out"
    rc = main(["run", str(CASE1), str(bad), "--out", str(out), "--quiet"])
    assert rc == 2
    assert not out.exists()


def test_console_script_exit_code(tmp_path):
    """The real entry point (a subprocess) exits 2 on bad input."""
    path = _write(tmp_path, "[sim]\nplant = 'characteristic'\ndt_s = 0\n")
    proc = subprocess.run([sys.executable, "-m", "hmc_jax.cli", "run", str(path), "--out",
                           str(tmp_path / "o")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "sim.dt_s" in proc.stderr
    assert not (tmp_path / "o").exists()


def test_paper_studies_are_valid():
    for i in range(1, 5):
        st = study_mod.load(CASE1.parent / f"case{i}.toml")
        assert st.study.name == f"case{i}"
