"""Engine compilations per test module, from a log the suite wrote while it ran.

Record (every process the suite starts inherits the variables, xdist workers and
``hmc-jax`` subprocesses included)::

    HMC_COMPILE_LOG=/tmp/compiles.log PYTHONPATH=benchmarks/compile_log \\
        python -m pytest -q -n auto --durations=40

then ``python benchmarks/suite_compiles.py /tmp/compiles.log``: per test module, the
XLA compilations of the engine (``jit(run)``: one per study structure, batch size and
recording flag) and of anything else over 1 s, with their seconds, and how many
programs the persistent cache served instead (``hits``). The log's lines are written
by ``benchmarks/compile_log/sitecustomize.py``: one per JAX compile event, with the
test that was running (``PYTEST_CURRENT_TEST``, inherited by child processes).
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


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log")
    a = ap.parse_args(argv)
    with open(a.log, encoding="utf-8") as f:
        rows = summarize(f)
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


if __name__ == "__main__":
    main()
