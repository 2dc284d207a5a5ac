"""What a benchmark result must say about where it ran: the CPU's model and widest
vector instruction set (a figure measured on AVX-512 is not one for AVX2), the number of
cores, the JAX devices, and whether the LMI iteration ran in the C++ CPU kernel or in
the pure-JAX path (``HMC_JAX_NO_KERNEL``, no compiler, a failed build), with the
kernel's lanes, the instruction set it was built for and its cache key.

The CPU part is :func:`hmc_jax.machine.cpu` (the same block ``hmc-jax info`` prints).
Every benchmark that writes a JSON result puts :func:`info` under its ``"machine"`` key.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's hmc_jax

from hmc_jax.machine import cpu  # noqa: E402


def kernel() -> dict:
    """The LMI kernel's state in this process: ``path`` ("ffi" or "jax"), ``reason``
    (why not the kernel), ``lanes``, ``isa`` (what it was built for) and ``key``."""
    from hmc_jax.lmi import kernel_path
    st = kernel_path.status()
    return {k: st.get(k) for k in ("path", "reason", "lanes", "isa", "key")}


def info() -> dict:
    """The machine block of a result: :func:`cpu`, the JAX devices and the kernel."""
    import jax

    k = kernel()
    return {"cpu": cpu(), "devices": [str(d) for d in jax.devices()],
            "default_backend": jax.default_backend(), "lmi_kernel": k,
            # the line older results carried, kept for reading them side by side
            "kernel": "cpu-kernel (C++ via jax.ffi)" if k["path"] == "ffi" else
                      f"pure-JAX (no kernel: {k['reason']})"}


__all__ = ["cpu", "info", "kernel"]
