"""``hmc-jax info``: what this installation runs on, for a bug report or a result's notes.

The versions (hmc_jax, Python, JAX, jaxlib, NumPy, SciPy, cvxpy, Clarabel, pandas), the
JAX devices, default backend and float64 setting, the CPU (:func:`hmc_jax.machine.cpu`),
the LMI kernel's state (:func:`hmc_jax.lmi.kernel_path.status`: path, reason, lanes,
instruction set, library, key, cache folder, compiler, build log) and the path the
engine's default settings take in this process, and JAX's persistent compilation cache
(folder, files, size; off unless ``JAX_COMPILATION_CACHE_DIR`` or a campaign's
``--compile-cache`` sets it), and the environment variables that change any of it.
:func:`gather` is the dict (``--json``), :func:`text` its
lines. Asking for the kernel's state builds it if it is not built yet (as the first
engine run would).
"""
from __future__ import annotations

import os
from pathlib import Path

from .machine import cpu


def _kernel() -> dict:
    from .lmi import kernel_path
    try:
        return kernel_path.status()
    except Exception as exc:  # noqa: BLE001 - info reports, never fails
        return {"path": "jax", "reason": f"kernel status failed: {type(exc).__name__}: {exc}"}


def _engine_path() -> dict:
    """The LMI path of the engine's default settings (``kernel = "auto"`` for the solve
    and the tracking step) in this process."""
    from .lmi import IPMConfig, TrackConfig, kernel_path
    try:
        return kernel_path.describe(IPMConfig(), TrackConfig())
    except Exception as exc:  # noqa: BLE001
        return {"path": "unknown", "reason": f"{type(exc).__name__}: {exc}",
                "label": "unknown"}


def compile_cache() -> dict:
    """JAX's persistent compilation cache in this process: ``{"dir", "files", "bytes"}``
    (``dir`` None: off)."""
    import jax
    d = jax.config.jax_compilation_cache_dir or None
    out = {"dir": d, "files": None, "bytes": None}
    if d and Path(d).is_dir():
        files = [p for p in Path(d).rglob("*") if p.is_file()]
        out.update(files=len(files), bytes=sum(p.stat().st_size for p in files))
    return out


def gather() -> dict:
    """Everything ``hmc-jax info`` says, as a JSON-ready dict."""
    import jax

    from .campaign.folder import versions
    v = versions()
    devices = v.pop("devices")
    return {"versions": v,
            "jax": {"default_backend": jax.default_backend(), "devices": devices,
                    "x64": bool(jax.config.jax_enable_x64)},
            "cpu": cpu(), "lmi_kernel": _kernel(), "engine_lmi_kernel": _engine_path(),
            "compilation_cache": compile_cache(), "environment": environment()}


def _size(n: int) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return ""  # unreachable


def kernel_lines(k: dict) -> list[str]:
    """The kernel's state as text lines (also ``--build-kernel``'s output)."""
    head = (f"LMI kernel: ffi (C++ through jax.ffi), {k.get('lanes')} lanes, built for "
            f"{k.get('isa')}, key {k.get('key')}" if k.get("path") == "ffi" else
            f"LMI kernel: not used, pure JAX ({k.get('reason')})")
    out = [head]
    for name in ("library", "cache", "compiler", "compiler_version", "failed_record"):
        if k.get(name):
            out.append(f"  {name}: {k[name]}")
    if k.get("flags"):
        out.append(f"  flags: {' '.join(k['flags'])}")
    log = k.get("build_log")
    if log:
        if len(str(log)) < 4096 and Path(str(log)).is_file():
            out.append(f"  build log: {log}")
        else:
            tail = str(log).rstrip().splitlines()[-20:]
            out += ["  build log (last lines):"] + [f"    {ln}" for ln in tail]
    return out


def text(info: dict) -> str:
    """The terminal's form of :func:`gather`."""
    v, j, c = info["versions"], info["jax"], info["cpu"]
    e, cc = info["engine_lmi_kernel"], info["compilation_cache"]
    rest = ", ".join(f"{k} {v[k]}" for k in v if k not in ("hmc_jax", "python"))
    lines = [f"hmc_jax {v.get('hmc_jax')} (Python {v.get('python')})",
             f"versions: {rest}",
             f"JAX: default backend {j['default_backend']}, devices {', '.join(j['devices'])}, "
             f"x64 {'on' if j['x64'] else 'OFF'}",
             f"CPU: {c['model']}, widest vector ISA {c['isa']}, {c['cores']} cores"]
    lines += kernel_lines(info["lmi_kernel"])
    lines.append(f"engine's LMI path (default settings): {e.get('label')}"
                 + (f" ({e['reason']})" if e.get("reason") else ""))
    if cc["dir"] is None:
        lines.append("JAX compilation cache: off (JAX_COMPILATION_CACHE_DIR, or hmc-jax "
                     "campaign --compile-cache DIR)")
    elif cc["files"] is None:
        lines.append(f"JAX compilation cache: {cc['dir']} (not created yet)")
    else:
        lines.append(f"JAX compilation cache: {cc['dir']} ({cc['files']} files, "
                     f"{_size(cc['bytes'])})")
    if info.get("environment"):
        lines.append("environment: " + ", ".join(f"{k}={v}" for k, v in
                                                 info["environment"].items()))
    return "\n".join(lines)


def environment() -> dict:
    """The environment variables that change the LMI path or the kernel's build."""
    names = ("HMC_JAX_NO_KERNEL", "HMC_JAX_KERNEL_CACHE", "HMC_JAX_KERNEL_LANES",
             "HMC_JAX_KERNEL_MARCH", "CXX", "JAX_PLATFORMS", "JAX_COMPILATION_CACHE_DIR")
    return {n: os.environ[n] for n in names if n in os.environ}


__all__ = ["compile_cache", "environment", "gather", "kernel_lines", "text"]
