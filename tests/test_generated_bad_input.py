"""Generated bad study files (issue 10: "never a traceback, never a silently wrong number").

Valid study files are parsed, shortened, mutated by Hypothesis (a key deleted, retyped,
scaled, set to NaN/inf, a range swapped, an unknown key added; or the file's text
truncated, re-encoded, given a byte-order mark), written back and given to
``hmc_jax.study.load`` and to ``hmc-jax run`` in-process. Each example must end in one
of two ways: accepted (exit 0 and a complete output folder) or refused (exit 2, one
line ``hmc-jax: error: ...`` naming the mutated key, nothing written). Anything else is
an escape. Run with ``-s`` to see the counts.
"""
from __future__ import annotations

import contextlib
import copy
import io
import json
import math
import re
import tempfile
import time
import tomllib
from collections import Counter
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hmc_jax import study as study_mod
from hmc_jax.cli import main
from hmc_jax.errors import StudyError

ROOT = Path(__file__).resolve().parents[1]
BASE_FILES = [ROOT / "studies" / "paper" / "case1.toml",
              ROOT / "studies" / "mc" / "aero_uniform.toml",
              ROOT / "tests" / "data" / "mc_tiny.toml"]

# Every base is shortened to WINDOW + EXTRA control steps so that an accepted example is
# cheap to simulate (a few seconds). A run is simulated only when it stays that short.
WINDOW, EXTRA, MAX_RUN_STEPS = 8, 6, 40
#: Accepted examples that are simulated end to end (the rest are loaded and validated).
RUN_BUDGET = 25


# --- a small TOML writer -------------------------------------------------------------

_BARE = re.compile(r"[A-Za-z0-9_-]+")


def _key(k: str) -> str:
    return k if _BARE.fullmatch(k) else json.dumps(k, ensure_ascii=False)


def _value(v) -> str:
    """An inline TOML value (inline tables and arrays nest)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        # A JSON string is a TOML basic string (\uXXXX escapes included).
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(type(v))


def dumps(table: dict, prefix: tuple[str, ...] = ()) -> str:
    """TOML text of ``table``: scalars first, then one ``[a.b]`` header per sub-table;
    the tables under ``[dispersions]`` are written inline, as the study files do."""
    inline = prefix == ("dispersions",)
    lines = [f"{_key(k)} = {_value(v)}" for k, v in table.items()
             if inline or not isinstance(v, dict)]
    for k, v in table.items():
        if isinstance(v, dict) and not inline:
            lines.append("\n[" + ".".join(_key(p) for p in prefix + (k,)) + "]")
            lines.append(dumps(v, prefix + (k,)))
    return "\n".join(lines)


def _shorten(table: dict) -> dict:
    t = copy.deepcopy(table)
    sim = t.setdefault("sim", {})
    dt = sim.get("dt_s", 0.01)
    sim["duration_s"] = round((WINDOW + EXTRA) * dt, 12)
    sim["settle_s"] = round((WINDOW + 2) * dt, 12)
    t.setdefault("identifier", {})["window"] = WINDOW
    return t


BASES = [_shorten(tomllib.loads(p.read_text(encoding="utf-8"))) for p in BASE_FILES]
# A fourth base with explicit dispersions of every kind, for swapped ranges, std <= 0,
# inverted truncations and the like.
BASES.append(copy.deepcopy(BASES[1]))
BASES[-1]["dispersions"].update({
    "kye": {"dist": "uniform", "lo": 23.0, "hi": 25.0},
    "kxz": {"dist": "normal", "mean": -0.0126, "std": 0.001},
    "disturbance_pitch_rad_s2": {"dist": "truncnormal", "mean": 1.0, "std": 0.2,
                                 "lo": 0.5, "hi": 1.5},
    "noise_variance_deg2": {"dist": "fixed", "value": 0.0}})


# --- mutations -----------------------------------------------------------------------

def _paths(t, prefix=()):
    """Every key path of a nested table, tables included (list elements excluded)."""
    for k, v in t.items():
        yield prefix + (k,)
        if isinstance(v, dict):
            yield from _paths(v, prefix + (k,))


def _tables(t, prefix=()):
    yield prefix
    for k, v in t.items():
        if isinstance(v, dict):
            yield from _tables(v, prefix + (k,))


def _get(t, path):
    for k in path:
        t = t[k]
    return t


_TEXT = st.text(st.sampled_from("abc_-./ é\\\"'\n\t\x00"), max_size=12)
_RETYPED = st.one_of(_TEXT, st.booleans(), st.integers(-10 ** 30, 10 ** 30),
                     st.floats(allow_nan=True, allow_infinity=True),
                     st.lists(st.floats(-1e3, 1e3), max_size=4),
                     st.dictionaries(st.sampled_from(["a", "lo", "dist"]), st.integers(0, 3),
                                     max_size=2))
_FACTORS = [0.0, -1.0, 1e300, 1e-300, 2.0, 0.5]
_SPECIAL = [math.nan, math.inf, -math.inf]


@st.composite
def key_mutation(draw):
    """(table, dotted path of the mutated key or None, what was done)."""
    t = copy.deepcopy(draw(st.sampled_from(BASES)))
    kind = draw(st.sampled_from(["delete", "retype", "scale", "special", "swap", "unknown"]))
    if kind == "unknown":
        where = draw(st.sampled_from(list(_tables(t))))
        name = draw(st.sampled_from(["zz", "speed", "Sim", "kx x"]))
        new = draw(st.one_of(st.integers(0, 3), st.just({"x": 1})))
        _get(t, where)[name] = new
        return t, ".".join(where + (name,)), kind
    paths = list(_paths(t))
    if kind in ("scale", "special"):
        paths = [p for p in paths if _numbers(_get(t, p))]
    elif kind == "swap":
        paths = [p for p in paths if isinstance(_get(t, p), list) and len(_get(t, p)) == 2]
        paths += [p for p in _paths(t) if isinstance(_get(t, p), dict)
                  and "lo" in _get(t, p) and "hi" in _get(t, p)]
    if not paths:
        return t, None, "none"
    path = draw(st.sampled_from(paths))
    parent, key = _get(t, path[:-1]), path[-1]
    old = parent[key]
    if kind == "delete":
        del parent[key]
    elif kind == "retype":
        parent[key] = draw(_RETYPED)
    elif kind == "swap":
        if isinstance(old, list):
            parent[key] = old[::-1]
        else:
            old["lo"], old["hi"] = old["hi"], old["lo"]
    else:
        x = draw(st.sampled_from(_FACTORS if kind == "scale" else _SPECIAL))
        parent[key] = _apply(old, x, kind, draw(st.integers(0, 3)))
    return t, ".".join(path), kind


def _numbers(v) -> bool:
    return (isinstance(v, (int, float)) and not isinstance(v, bool)) or (
        isinstance(v, list) and any(_numbers(x) for x in v))


def _apply(v, x, kind, i):
    """Scale (or replace by a special value) a number, or one number of a list."""
    if isinstance(v, list):
        j = [k for k, e in enumerate(v) if _numbers(e)][i % sum(map(_numbers, v))]
        return [_apply(e, x, kind, i) if k == j else e for k, e in enumerate(v)]
    if kind == "special":
        return x
    return v * x if isinstance(v, float) else type(v)(v * x) if x in (0.0, -1.0) else v * x


@st.composite
def text_mutation(draw):
    """(file bytes, what was done): mutations of the text or its encoding."""
    text = dumps(draw(st.sampled_from(BASES)))
    kind = draw(st.sampled_from(["truncate", "utf-16", "latin-1", "random", "bom"]))
    data = text.encode()
    if kind == "truncate":
        data = data[:draw(st.integers(0, len(data)))]
    elif kind == "utf-16":
        data = text.encode(draw(st.sampled_from(["utf-16", "utf-16-le", "utf-32"])))
    elif kind == "latin-1":
        data = text.replace("[sim]", "[sim]\n# réglé à 0.01 s", 1).encode("latin-1")
    elif kind == "random":
        data = draw(st.binary(max_size=200))
    else:
        data = b"\xef\xbb\xbf" + data
    return data, kind


#: (file bytes, dotted path of the mutated key or None, kind of mutation)
EXAMPLES = st.one_of(key_mutation().map(lambda r: (dumps(r[0]).encode(), r[1], r[2])),
                     text_mutation().map(lambda r: (r[0], None, r[1])))


# --- the properties ------------------------------------------------------------------

def test_writer_round_trips_the_bases():
    for base in BASES:
        assert tomllib.loads(dumps(base)) == base
        study_mod.from_dict(base)  # every base is a valid study


def _counted(name, counts, prop):
    """Run the property ``prop`` with ``counts`` cleared, then print them and the time."""
    t0 = time.perf_counter()
    counts.clear()
    try:
        prop()
    finally:
        _report(name, counts, t0)


def _report(name, counts, t0):
    print(f"\n{name}: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
          + f" ({time.perf_counter() - t0:.0f} s)")


LOAD_COUNTS: Counter = Counter()


@settings(max_examples=300, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(EXAMPLES)
def _load_property(example):
    data, dotted, kind = example
    LOAD_COUNTS["generated"] += 1
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "study.toml"
        path.write_bytes(data)
        try:
            study_mod.load(path)
        except StudyError as exc:
            LOAD_COUNTS["refused"] += 1
            msg = str(exc)
            assert "\n" not in msg, msg
            if dotted is not None and kind != "delete":
                assert dotted in msg, (kind, dotted, msg)
            return
        except Exception as exc:  # an escape: fail with the example
            LOAD_COUNTS["escapes"] += 1
            raise AssertionError(f"{kind} {dotted}: {type(exc).__name__}: {exc}") from exc
        LOAD_COUNTS["accepted"] += 1


def test_load_gives_a_study_or_a_study_error_naming_the_key():
    """study.load: a Study, or a one-line StudyError that names the mutated key (a
    deleted key takes its default, so the error may name the key it conflicts with)."""
    _counted("study.load", LOAD_COUNTS, _load_property)
    assert LOAD_COUNTS["escapes"] == 0
    assert LOAD_COUNTS["accepted"] > 0 and LOAD_COUNTS["refused"] > 0


RUN_COUNTS: Counter = Counter()


def _cli_run(path: Path, out: Path) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main(["run", str(path), "--out", str(out), "--quiet"])
    return rc, err.getvalue()


def _check_complete(out: Path):
    m = json.loads((out / "metrics.json").read_text())
    assert (out / "trajectory.parquet").is_file()
    assert m["figures"] and all((out / f).is_file() for f in m["figures"]), m["figures"]


def _check_refused(rc, err, out: Path, dotted, kind):
    assert rc == 2, (rc, err)
    assert "Traceback" not in err, err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("hmc-jax: error: "), err
    if dotted is not None and kind != "delete":
        assert dotted in err, (kind, dotted, err)
    assert not out.exists()
    assert list(out.parent.iterdir()) == []  # no temporary folder left beside it


@settings(max_examples=200, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(EXAMPLES)
def _run_property(example):
    data, dotted, kind = example
    RUN_COUNTS["generated"] += 1
    with tempfile.TemporaryDirectory() as d_in, tempfile.TemporaryDirectory() as d_out:
        path, out = Path(d_in) / "study.toml", Path(d_out) / "out"
        path.write_bytes(data)
        try:
            st_ = study_mod.load(path)
        except StudyError:
            st_ = None
        if st_ is not None and (RUN_COUNTS["simulated"] >= RUN_BUDGET
                                or st_.n_steps > MAX_RUN_STEPS or st_.sim.substeps > 8):
            RUN_COUNTS["accepted, not simulated"] += 1  # valid; too costly to simulate
            return
        try:
            rc, err = _cli_run(path, out)
        except BaseException as exc:  # an escape (SystemExit included): fail with it
            RUN_COUNTS["escapes"] += 1
            raise AssertionError(f"{kind} {dotted}: {type(exc).__name__}: {exc}") from exc
        if st_ is None:
            RUN_COUNTS["refused"] += 1
            _check_refused(rc, err, out, dotted, kind)
        else:
            RUN_COUNTS["simulated"] += 1
            assert rc == 0, err
            _check_complete(out)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_run_accepts_with_complete_outputs_or_refuses_writing_nothing():
    """``hmc-jax run``: exit 0 and a complete folder, or exit 2, one error line, nothing
    written. Refused examples all go through the CLI; accepted ones are simulated up to
    RUN_BUDGET (a few seconds each), the rest only loaded."""
    _counted("hmc-jax run", RUN_COUNTS, _run_property)
    assert RUN_COUNTS["escapes"] == 0
    assert RUN_COUNTS["simulated"] > 0 and RUN_COUNTS["refused"] > 0
