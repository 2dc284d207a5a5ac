"""`hmc-jax run` on bad study files: exit code 2, a message naming the key and what is
allowed, and no output folder written (issue: "Bad input")."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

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
]


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


def _minimal(extra: str) -> str:
    # Each case is a self-contained small study so one table appears only once.
    return extra if extra.startswith("[sim") else "[sim]\nplant = 'characteristic'\n" + extra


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
