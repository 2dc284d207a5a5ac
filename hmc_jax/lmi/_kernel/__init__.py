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

Building (:mod:`._builder`, which says why each step is there). ``track_newton.cc``
includes the XLA FFI headers that jaxlib ships (``jax.ffi.include_dir()``) and is
compiled with the C++ compiler (``$CXX``, else ``c++``, ``g++`` or ``clang++`` on
``PATH``) for the instruction set that ``-march=native`` (or ``$HMC_JAX_KERNEL_MARCH``)
targets, with as many doubles per vector as its registers hold (``avx512f`` 8, ``avx2``
and ``avx`` 4, ``sse2`` and ``neon`` 2; ``$HMC_JAX_KERNEL_LANES`` overrides), into a
cache folder (``$HMC_JAX_KERNEL_CACHE``, else ``~/.cache/hmc_jax/kernels``) under a key
of everything that decides the binary (sources, jaxlib, compiler, flags, the CPU). One
process builds while the others wait on a lock file; the compiler runs under a
watchdog that kills it after ``$HMC_JAX_KERNEL_BUILD_TIMEOUT`` seconds (600) or when
the building process dies; the library is moved into place atomically and checked
against its checksum before every load, so no process loads a half-written or damaged
one. The compiler's output is kept in ``track_newton-<key>.log``; a failed build is
recorded in ``track_newton-<key>.failed`` and not tried again until the key changes or
:func:`build` is forced (``hmc-jax info --build-kernel``).

Falling back. No compiler, a failed build, an unwritable cache folder, a bad setting,
or ``HMC_JAX_NO_KERNEL`` set: :func:`available` is False, with the reason in
:func:`unavailable_reason` (and :func:`status`), and the engine runs the pure-JAX step
(``TrackConfig.kernel`` / ``IPMConfig.kernel`` = ``"auto"``; a one-line notice on
stderr, once per process, whatever the reason) or stops with
that reason (``"ffi"``). Nothing here raises for a missing kernel except
:func:`require` and ``use("ffi", …)``.
"""
from __future__ import annotations

import ctypes
import os
import sys
from functools import lru_cache
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import _builder
from ._builder import BuildError

TARGET = "hmc_track_newton"
IPM_TARGET = "hmc_ipm_run"
NOTICE = ("hmc_jax: the CPU LMI kernel is not in use ({reason}); the LMI iteration runs "
          "in pure JAX, about 3-5x slower on a CPU (hmc-jax info says more)")

_LIBRARY = None  # the loaded library (its FFI targets are registered once per process)
_TARGET = None  # the build _load used
_NOTICED = False  # the fallback notice was printed


def _library_path() -> Path:
    """Where the current environment's library is (or will be) cached."""
    return _builder.target().library


def _build(out: Path) -> None:
    """Compile the kernel for the current environment into ``out`` (RuntimeError with
    the compiler's message if it fails; nothing is left in ``out``'s folder)."""
    _builder.compile_to(_builder.target(), out)


def _register(path: Path) -> None:
    global _LIBRARY
    if _LIBRARY is not None:  # a second registration of a target name is an error
        return
    lib = ctypes.cdll.LoadLibrary(str(path))
    jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(lib.HmcTrackNewton),
                                platform="cpu")
    jax.ffi.register_ffi_target(IPM_TARGET, jax.ffi.pycapsule(lib.HmcIpmRun),
                                platform="cpu")
    _LIBRARY = lib


@lru_cache(maxsize=1)
def _load() -> str | None:
    """Build (if needed), verify, load and register the kernel; the reason if it cannot be."""
    global _TARGET
    if os.environ.get("HMC_JAX_NO_KERNEL"):
        return "HMC_JAX_NO_KERNEL is set"
    try:
        _TARGET = _builder.target()
        _register(_builder.ensure(_TARGET))
    except BuildError as exc:  # its message is the reason
        return str(exc)
    except Exception as exc:  # any failure means: run the pure-JAX step
        return f"{type(exc).__name__}: {exc}"
    return None


def available() -> bool:
    """True when the CPU kernel is built and registered (builds it on first call)."""
    return _load() is None


def unavailable_reason() -> str | None:
    """Why :func:`available` is False (None when it is True)."""
    return _load()


def build(force: bool = False) -> dict:
    """Build the kernel now, for the current environment, and return :func:`status`.
    ``force``: also after a recorded failed build, and replacing a cached library (the
    record, the library and its checksum are removed first). A process that had the
    kernel registered already keeps running the library it loaded."""
    global _TARGET
    _load.cache_clear()
    _builder.clear_caches()
    if force:
        _TARGET = _builder.target()
        try:
            _builder.ensure(_TARGET, force=True)
        except Exception:  # noqa: BLE001  (status() gives the reason: the record)
            pass
    return status()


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
    if jax.default_backend() != "cpu":
        return False
    if not available():
        _notice(unavailable_reason())
        return False
    return True


def _notice(reason: str) -> None:
    """One line on stderr, once per process, when ``"auto"`` falls back on a CPU
    (``HMC_JAX_NO_KERNEL`` included: a variable left set in a shell is a slowdown too):
    a silent 3-5x slowdown is the failure a user cannot see. Printed, not
    ``warnings.warn``: warning filters hide it."""
    global _NOTICED
    if _NOTICED:
        return
    _NOTICED = True
    print(NOTICE.format(reason=" ".join(str(reason).split())), file=sys.stderr, flush=True)


def require() -> None:
    """Build and register the kernel before a call is traced (or say why it cannot)."""
    if not available():
        raise RuntimeError(f"the CPU kernel is not available: {unavailable_reason()}")


def status() -> dict:
    """Which LMI path a CPU process runs and why (builds the kernel on first call).

    ``path`` "ffi" when the C++ kernel is built and registered, else "jax" with
    ``reason`` (str, else None); ``lanes`` (int) the doubles per vector of the build and
    ``isa`` the widest instruction set it targets ("avx512f", "avx2", "avx", "sse2",
    "neon", "generic"), both None when no compiler could be asked (or the lanes setting
    is invalid); ``library`` the cached shared object, ``key`` its cache key, ``cache``
    the folder; ``compiler`` the compiler's path as found ("" when none),
    ``compiler_version`` its ``--version`` line, ``flags`` the compiler flags (list, the
    ``-march``/``-m`` ones also as ``march``); ``build_log`` the compiler's command and
    output of the last build of this key, ``failed_record`` the record of a failed build
    (the paths, None when there is no such file)."""
    reason = _load()
    try:
        t = _TARGET if _TARGET is not None else _builder.target()
    except Exception as exc:  # noqa: BLE001  (no target: the reason says why)
        return {"path": "jax" if reason else "ffi", "reason": reason or repr(exc),
                "lanes": None, "isa": None, "library": None, "key": None,
                "cache": str(_builder.cache_dir()), "compiler": "", "flags": [],
                "compiler_version": None, "march": [], "build_log": None,
                "failed_record": None}
    log, failed = t.file(".log"), t.file(".failed")
    return {"path": "jax" if reason else "ffi", "reason": reason,
            "lanes": t.lanes, "isa": t.isa, "library": str(t.library), "key": t.key,
            "cache": str(t.cache), "compiler": " ".join(t.compiler),
            "flags": list(t.flags), "compiler_version": t.compiler_version,
            "march": list(t.march), "build_log": str(log) if log.exists() else None,
            "failed_record": str(failed) if failed.exists() else None}
