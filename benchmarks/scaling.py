"""Campaign throughput in-process and on Dask workers, and the compile cache, on the same draws.

    python benchmarks/scaling.py --json OUT.json [--study studies/mc/aero_uniform.toml]
        [--draws 16] [--chunk 8] [--duration-s 6]

Each configuration is a real ``hmc-jax campaign`` command (a fresh process, a fresh
folder) on the same study, seed, draws and chunk size; the study's ``sim.duration_s``
is set to ``--duration-s`` so that a run takes minutes, not half an hour. Measured:

- ``wall_s``: the whole command (imports, cluster start, compiles, chunks, table);
- ``draws_per_s``: draws / wall_s, and the ratio to the in-process baseline (cold);
- ``first_chunk_s_per_process``: each process's first chunk, which pays its compile
  (or its load from the persistent cache), from the manifest; ``steady_chunk_s``: the
  median of the other chunks; their difference is the compile (or load) time;
- ``rows_identical``: the table equals the in-process baseline's, bitwise.

Configurations: in-process without a cache (the baseline); in-process with an empty
``--compile-cache`` (cold) and again with it filled (warm); ``--workers 1`` and
``--workers 2`` with an empty cache each, and ``--workers 2`` again with its cache
filled. On a 2-core machine two workers compete for the cores with each other (and the
driver), so the speed-up is bounded by 2.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import re
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]


def _study(path: Path, duration: float, tmp: Path) -> Path:
    """A copy of the study file with its ``[sim] duration_s`` line set to ``duration``."""
    text, n = re.subn(r"(?m)^duration_s\s*=\s*[^#\n]*", f"duration_s = {duration}",
                      path.read_text(), count=1)
    if n != 1:
        raise SystemExit(f"{path}: no 'duration_s = ...' line to shorten")
    p = tmp / path.name
    p.write_text(text)
    return p


def _run(study: Path, out: Path, draws: int, chunk: int, extra: list[str]) -> dict:
    cmd = [sys.executable, "-m", "hmc_jax.cli", "campaign", str(study), "--out", str(out),
           "--draws", str(draws), "--chunk", str(chunk), "--quiet", *extra]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    t0 = time.perf_counter()
    res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{res.stderr}")
    run = json.loads((out / "manifest.json").read_text())["runs"][-1]
    later = [c["seconds"] for c in run["chunks"] if not c["first_in_process"]]
    return {"args": extra, "wall_s": wall, "draws_per_s": draws / wall,
            "executor": run["executor"], "first_chunk_s_per_process":
                run["first_chunk_s_per_process"],
            "steady_chunk_s": statistics.median(later) if later else None,
            "chunks_per_worker": pd.Series([c["worker"] for c in run["chunks"]])
                .value_counts().to_dict()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--study", default=str(ROOT / "studies" / "mc" / "aero_uniform.toml"))
    ap.add_argument("--draws", type=int, default=16)
    ap.add_argument("--chunk", type=int, default=8)
    ap.add_argument("--duration-s", type=float, default=6.0)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        study = _study(Path(a.study), a.duration_s, tmp)
        configs = [("in_process", []),
                   ("in_process_cache_cold", ["--compile-cache", str(tmp / "c1")]),
                   ("in_process_cache_warm", ["--compile-cache", str(tmp / "c1")]),
                   ("workers_1", ["--workers", "1", "--compile-cache", str(tmp / "c2")]),
                   ("workers_2", ["--workers", "2", "--compile-cache", str(tmp / "c3")]),
                   ("workers_2_cache_warm", ["--workers", "2", "--compile-cache",
                                             str(tmp / "c3")])]
        results, tables = {}, {}
        for name, extra in configs:
            out = tmp / name
            print(f"{name} ...", file=sys.stderr, flush=True)
            results[name] = _run(study, out, a.draws, a.chunk, extra)
            tables[name] = pd.read_parquet(out / "draws.parquet")
            print(f"  {results[name]['wall_s']:.1f} s", file=sys.stderr, flush=True)
        base = results["in_process"]
        for name, r in results.items():
            r["speedup_vs_in_process"] = r["draws_per_s"] / base["draws_per_s"]
            r["rows_identical"] = bool(tables[name].equals(tables["in_process"]))
    import _machine
    doc = {"study": a.study, "duration_s": a.duration_s, "draws": a.draws, "chunk": a.chunk,
           "machine": {**_machine.info(), "cpus": os.cpu_count(),
                       "platform": platform.platform(), "python": platform.python_version()},
           "results": results}
    Path(a.json).write_text(json.dumps(doc, indent=2) + "\n")
    for name, r in results.items():
        print(f"{name:24s} wall {r['wall_s']:7.1f} s  {r['draws_per_s']:6.3f} draws/s  "
              f"x{r['speedup_vs_in_process']:.2f}  first chunks "
              f"{[round(v, 1) for v in r['first_chunk_s_per_process'].values()]}  steady "
              f"{r['steady_chunk_s'] and round(r['steady_chunk_s'], 2)} s  identical "
              f"{r['rows_identical']}")
    return 0 if all(r["rows_identical"] for r in results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
