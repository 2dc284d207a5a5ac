"""Engine compilations per test module, from a log the suite wrote while it ran.

Record (every process the suite starts inherits the variables, xdist workers and
``hmc-jax`` subprocesses included)::

    HMC_COMPILE_LOG=/tmp/compiles.log PYTHONPATH=benchmarks/compile_log \\
        python -m pytest -q -n auto --durations=40

then ``python benchmarks/suite_compiles.py /tmp/compiles.log [--programs S]``: per test module, the
XLA compilations of the engine (``jit(run)``: one per study structure, batch size and
recording flag) and of anything else over 1 s, with their seconds, and how many
programs the persistent cache served instead (``hits``). The log's lines are written
by ``benchmarks/compile_log/sitecustomize.py``: one per JAX compile event, with the
test that was running (``PYTEST_CURRENT_TEST``, inherited by child processes).

``--programs S``: a second table, one row per program whose tracing, lowering and XLA
compile took at least S seconds together in one process: the test, the program's name,
the three times (tracing and lowering are paid in every process, a persistent cache hit
included; logs written before the tracing lines were recorded show them as blank).
"""
from __future__ import annotations

import argparse
import collections
import re

_DONE = re.compile(r"Finished XLA compilation of jit\((?P<name>[^)]*)\) in (?P<s>[0-9.]+) sec")
_HIT = re.compile(r"Persistent compilation cache hit for '(?P<name>[^']*)'")
_MISS = re.compile(r"PERSISTENT COMPILATION CACHE MISS for '(?P<name>[^']*)'")


def summarize(lines):
    rows = collections.defaultdict(lambda: {"engine_compiles": 0, "engine_s": 0.0,
                                            "other_over_1s": 0, "other_s": 0.0,
                                            "engine_hits": 0, "hits": 0})
    hit_pending = collections.defaultdict(set)  # (pid, name) loaded from the cache
    for line in lines:
        parts = line.rstrip("\n").split("\t")
        if len(parts) < 4:
            continue
        _, pid, test, msg = parts[:4]
        module = test.split("::")[0] if "::" in test else "(outside a test)"
        r = rows[module]
        if m := _HIT.search(msg):
            r["hits"] += 1
            r["engine_hits"] += m["name"] == "jit_run"
            hit_pending[pid].add(m["name"])
        elif m := _DONE.search(msg):
            key = "jit_" + m["name"].replace("<", "_").replace(">", "_")
            if key in hit_pending[pid]:  # this "compilation" was a load from the cache
                hit_pending[pid].discard(key)
                continue
            s = float(m["s"])
            if m["name"] == "run":
                r["engine_compiles"] += 1
                r["engine_s"] += s
            elif s > 1.0:
                r["other_over_1s"] += 1
                r["other_s"] += s
    return dict(sorted(rows.items()))


_TRACE = re.compile(r"Finished tracing (?P<name>\S+) for jit in (?P<s>[0-9.]+) sec")
_LOWER = re.compile(r"Finished jaxpr to MLIR module conversion (?P<name>\S+) in (?P<s>[0-9.]+) sec")


def programs(lines, threshold: float):
    """One dict per program built in a process (tracing, lowering, compile or cache
    hit), in log order, for those of at least ``threshold`` seconds in all."""
    out, open_ = [], {}  # open_: (pid, jit name) -> the row being filled
    for line in lines:
        parts = line.rstrip("\n").split("\t")
        if len(parts) < 4:
            continue
        _, pid, test, msg = parts[:4]
        for rx, field in ((_TRACE, "trace_s"), (_LOWER, "lower_s"), (_DONE, "compile_s")):
            m = rx.search(msg)
            if not m:
                continue
            name = m["name"] if rx is not _DONE else "jit(" + m["name"] + ")"
            name = name if name.startswith("jit(") else f"jit({name})"
            row = open_.setdefault((pid, name), {"test": test, "program": name, "trace_s": None,
                                                 "lower_s": None, "compile_s": None,
                                                 "cache_hit": False})
            row[field] = float(m["s"])
            if field == "compile_s":
                out.append(open_.pop((pid, name)))
        if m := _HIT.search(msg):
            key = (pid, "jit(" + m["name"].removeprefix("jit_") + ")")
            if key in open_:
                open_[key]["cache_hit"] = True
    total = lambda r: sum(r[k] or 0.0 for k in ("trace_s", "lower_s", "compile_s"))  # noqa: E731
    return [dict(r, total_s=total(r)) for r in out if total(r) >= threshold]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log")
    ap.add_argument("--programs", type=float, default=None, metavar="S")
    a = ap.parse_args(argv)
    with open(a.log, encoding="utf-8") as f:
        lines = f.readlines()
    rows = summarize(lines)
    print("| module | engine compiles | engine compile s | other compiles > 1 s | their s | "
          "loaded from the cache (engine / all) |")
    print("|---|---|---|---|---|---|")
    tot = collections.Counter()
    for mod, r in rows.items():
        print(f"| {mod} | {r['engine_compiles']} | {r['engine_s']:.0f} | {r['other_over_1s']} | "
              f"{r['other_s']:.0f} | {r['engine_hits']} / {r['hits']} |")
        tot.update(r)
    print(f"| **all** | {tot['engine_compiles']} | {tot['engine_s']:.0f} | {tot['other_over_1s']} "
          f"| {tot['other_s']:.0f} | {tot['engine_hits']} / {tot['hits']} |")
    if a.programs is not None:
        fmt = lambda v: "" if v is None else f"{v:.0f}"  # noqa: E731
        print("\n| test | program | tracing s | lowering s | XLA compile s | all s |")
        print("|---|---|---|---|---|---|")
        for r in sorted(programs(lines, a.programs), key=lambda r: -r["total_s"]):
            hit = " (cache hit)" if r["cache_hit"] else ""
            print(f"| {r['test']} | {r['program']} | {fmt(r['trace_s'])} | {fmt(r['lower_s'])} | "
                  f"{fmt(r['compile_s'])}{hit} | {r['total_s']:.0f} |")


if __name__ == "__main__":
    main()
