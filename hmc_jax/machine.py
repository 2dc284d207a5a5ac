"""The machine a process runs on, as a result must state it: the CPU's model, its widest
vector instruction set (a figure measured on AVX-512 is not one for AVX2) and its cores.

Read from ``/proc/cpuinfo`` where there is one (Linux; ``Features`` on ARM), else from
:mod:`platform`. Used by ``hmc-jax info`` (:mod:`hmc_jax.info`) and by every benchmark's
``machine`` block (benchmarks/_machine.py).
"""
from __future__ import annotations

import os
import platform
from pathlib import Path

#: vector instruction sets, widest first: the first one the CPU's flags hold is its ``isa``
ISA = ("avx512f", "avx2", "avx", "sse2", "asimd", "neon")


def cpu() -> dict:
    """``{"model", "isa", "cores"}`` from /proc/cpuinfo where there is one."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, val = line.partition(":")
            key = key.strip()
            if key == "model name" and model in ("", platform.machine(), platform.processor()):
                model = val.strip()
            elif key in ("flags", "Features") and not flags:
                flags = set(val.split())
    except OSError:
        pass
    isa = next((f for f in ISA if f in flags), platform.machine())
    return {"model": model, "isa": isa, "cores": os.cpu_count()}


__all__ = ["ISA", "cpu"]
