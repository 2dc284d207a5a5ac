"""What a benchmark result must say about where it ran: the CPU's model and widest
vector instruction set (a figure measured on AVX-512 is not one for AVX2), the number of
cores, the JAX devices, and whether the LMI iteration ran in the C++ CPU kernel or in
the pure-JAX path (``HMC_JAX_NO_KERNEL``, no compiler, a failed build)."""
from __future__ import annotations

import os
import platform
from pathlib import Path

_ISA = ("avx512f", "avx2", "avx", "sse2", "asimd", "neon")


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
    isa = next((f for f in _ISA if f in flags), platform.machine())
    return {"model": model, "isa": isa, "cores": os.cpu_count()}


def info() -> dict:
    """The machine block of a result: :func:`cpu`, the JAX devices and the kernel path."""
    import jax

    from hmc_jax.lmi import _kernel
    ok = _kernel.available()
    return {"cpu": cpu(), "devices": [str(d) for d in jax.devices()],
            "kernel": "cpu-kernel (C++ via jax.ffi)" if ok else
                      f"pure-JAX (no kernel: {_kernel.unavailable_reason()})"}
