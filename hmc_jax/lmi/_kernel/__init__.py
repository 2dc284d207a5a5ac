"""CPU kernels of the LMI iteration through ``jax.ffi`` (C++, built on first use):
the tracking step's Newton iterations and the solve's predictor-corrector loop.

Why a kernel: the tracking step is about forty XLA fusions over arrays of a few
hundred 11×11 (and 5×5, 4×4, 1×1) blocks, each memory-bound at this size
(docs/engine.md, "Issue 19's targets: where they stand"); one C++ loop over the
instances keeps each instance's Newton step in L1. The pure-JAX step
(``_jax_track._newton``) stays the reference the kernel is tested against, the path
on every other backend (a GPU runs the same program unchanged), and the derivative:
the kernel's ``jax.jvp`` is the JAX step's (:func:`track_iterate` is a
``jax.custom_jvp``).

Building. ``track_newton.cc`` includes the XLA FFI headers that jaxlib ships
(``jax.ffi.include_dir()``) and is compiled with the C++ compiler on ``PATH``
(``$CXX`` or ``c++``) into a cache folder (``$HMC_JAX_KERNEL_CACHE``, else
``~/.cache/hmc_jax/kernels``), once per source, jaxlib version, compiler flags and
CPU model; one process builds while the others wait on a lock file, and the library
is moved into place atomically, so no process ever loads a half-written one. No compiler, or a failed build:
:func:`available` is False, with the reason in :func:`unavailable_reason`, and the
engine runs the pure-JAX step (``TrackConfig.kernel`` / ``IPMConfig.kernel`` =
``"auto"``) or stops with that reason (``"ffi"``).
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from functools import lru_cache
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

try:  # POSIX: builds serialised by a lock file
    import fcntl
except ImportError:  # elsewhere each process builds (the atomic move still holds)
    fcntl = None

_SOURCE = Path(__file__).with_name("track_newton.cc")
TARGET = "hmc_track_newton"
IPM_TARGET = "hmc_ipm_run"
_FLAGS = ("-O3", "-march=native", "-fno-math-errno", "-std=c++17", "-shared", "-fPIC", "-w")


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("model name", "flags")):
                return line
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _cache_dir() -> Path:
    env = os.environ.get("HMC_JAX_KERNEL_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "hmc_jax" / "kernels"


def _library_path() -> Path:
    import jaxlib

    key = hashlib.sha256()
    for part in (_SOURCE.read_bytes(), _SOURCE.with_suffix(".h").read_bytes(), jaxlib.__version__.encode(), " ".join(_FLAGS).encode(),
                 _cpu_model().encode(), platform.machine().encode()):
        key.update(part)
        key.update(b"\0")
    return _cache_dir() / f"track_newton-{key.hexdigest()[:16]}.so"


def _build(out: Path) -> None:
    cxx = os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")
    if not cxx:
        raise RuntimeError("no C++ compiler on PATH (set CXX)")
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
    os.close(fd)
    try:
        cmd = [cxx, *_FLAGS, "-I", jax.ffi.include_dir(), str(_SOURCE), "-o", tmp]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr[-2000:]}")
        os.replace(tmp, out)  # atomic: another process sees the old or the new file
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@lru_cache(maxsize=1)
def _load() -> str | None:
    """Build (if needed), load and register the kernel; the reason if it cannot be."""
    if os.environ.get("HMC_JAX_NO_KERNEL"):
        return "HMC_JAX_NO_KERNEL is set"
    try:
        path = _library_path()
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            # one build at a time (pytest-xdist workers, Dask workers on one host): the
            # others wait on the lock and then find the library
            with open(path.with_suffix(".lock"), "w") as lock:
                if fcntl is not None:
                    fcntl.flock(lock, fcntl.LOCK_EX)
                if not path.exists():
                    _build(path)
        lib = ctypes.cdll.LoadLibrary(str(path))
        jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(lib.HmcTrackNewton),
                                    platform="cpu")
        jax.ffi.register_ffi_target(IPM_TARGET, jax.ffi.pycapsule(lib.HmcIpmRun),
                                    platform="cpu")
    except Exception as exc:  # any failure means: run the pure-JAX step
        return f"{type(exc).__name__}: {exc}"
    return None


def available() -> bool:
    """True when the CPU kernel is built and registered (builds it on first call)."""
    return _load() is None


def unavailable_reason() -> str | None:
    """Why :func:`available` is False (None when it is True)."""
    return _load()


# ------------------------------------------------------------------------------ layout


def dense_basis(vals, nz, N: int, T: int):
    """The ``(N, T)`` basis from its values at the flat positions ``nz`` (``j·T + t``)."""
    return jnp.zeros(N * T, vals.dtype).at[np.asarray(nz, np.int64)].set(vals).reshape(N, T)


def groups_of_flat(F0, Fz, shapes):
    """The kernel's flat layout (``F0`` (T,), ``Fz`` (N, T)) → the reference's
    ``BlockGroup``s (``shapes``: per group ``((nb, k, k), (nb, N, k, k))``)."""
    from .._jax_problem import BlockGroup

    groups, o = [], 0
    N = Fz.shape[0]
    for s0, _ in shapes:
        n = int(np.prod(s0))
        nb, k = s0[0], s0[-1]
        groups.append(BlockGroup(F0=F0[o:o + n].reshape(s0),
                                 Fz=jnp.moveaxis(Fz[:, o:o + n].reshape((N, nb, k, k)), 0, 1)))
        o += n
    return tuple(groups)


def flatten_blocks(X):
    """A tuple over groups of (nb, k, k) → one flat (T,) vector."""
    return jnp.concatenate([Xi.reshape(-1) for Xi in X])


def unflatten_blocks(flat, like):
    """Inverse of :func:`flatten_blocks` with the group shapes of ``like``."""
    out, o = [], 0
    for Xi in like:
        n = int(np.prod(Xi.shape))
        out.append(flat[o:o + n].reshape(Xi.shape))
        o += n
    return tuple(out)


KERNELS = ("auto", "ffi", "jax")


def use(kernel: str, field: str) -> bool:
    """Whether a ``kernel`` setting (``"auto"``, ``"ffi"`` or ``"jax"``, named ``field`` in
    errors) runs the CPU kernel; decided at trace time."""
    if kernel not in KERNELS:
        raise ValueError(f"{field}: got {kernel!r}, allowed {KERNELS}")
    if kernel == "jax":
        return False
    if kernel == "ffi":
        if not available():
            raise RuntimeError(f"{field} = 'ffi' but the CPU kernel is not available: "
                               f"{unavailable_reason()}")
        return True
    return jax.default_backend() == "cpu" and available()


def require() -> None:
    """Build and register the kernel before a call is traced (or say why it cannot)."""
    if not available():
        raise RuntimeError(f"the CPU kernel is not available: {unavailable_reason()}")
