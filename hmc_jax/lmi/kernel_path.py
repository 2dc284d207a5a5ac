"""Which LMI path a configuration runs in this process: the C++ CPU kernel or pure JAX.

Each iteration has its own setting, read at trace time: the solve's loop
``IPMConfig.kernel`` and the tracking step's Newton steps ``TrackConfig.kernel``
(``"auto"``, ``"ffi"``, ``"jax"``; :func:`hmc_jax.lmi._kernel.use`). ``"auto"`` runs the
kernel when the default JAX backend is the CPU and the kernel is built
(:func:`status`); otherwise, or with ``HMC_JAX_NO_KERNEL`` set, pure JAX. The two compute
the same iteration to rounding, but a closed loop's discrete decisions (re-solve or
follow, certified or not) can amplify rounding into other rows (measured on a tiny
study: ``lmi_budget_hits`` off by up to 7 of 16), so every row and manifest records its
path and a replay on the other path says that it cannot be bitwise.

A path is a small dict: ``{"path": "ffi", "lanes", "isa", "key"}`` or ``{"path": "jax",
"reason"}``; ``{"path": "unavailable", "reason"}`` for a setting ``"ffi"`` that cannot run
(the engine stops with that reason); where the solve and the tracking step differ,
``{"path": "mixed", "solve": …, "track": …}``. :func:`label` is its compact form for a
table row: ``"ffi/avx2x4"``, ``"jax"``.
"""
from __future__ import annotations

import jax

from . import _kernel
from ._jax_ipm import IPMConfig
from ._jax_track import TrackConfig

#: why a forward-mode derivative runs pure JAX whatever the setting (the kernels'
#: ``custom_jvp`` rules differentiate the JAX iteration, primal included)
DERIVATIVE_REASON = ("forward-mode derivative: the kernel's JVP runs the pure-JAX "
                     "iteration, primal included")


def status() -> dict:
    """The kernel's state in this process (builds it on first call): path, reason,
    lanes, isa, library, key, cache, compiler, flags (:func:`hmc_jax.lmi._kernel.status`)."""
    return _kernel.status()


def build(force: bool = False) -> dict:
    """Build the kernel now (``force``: also after a recorded failed build) and return
    :func:`status`."""
    fn = getattr(_kernel, "build", None)  # looked up at call time: provided by _kernel
    if fn is None:
        raise RuntimeError("this hmc_jax's kernel module has no build() entry point")
    return fn(force=force)


def _ffi(st: dict) -> dict:
    return {"path": "ffi", "lanes": st.get("lanes"), "isa": st.get("isa"), "key": st.get("key")}


def _jax(reason: str) -> dict:
    return {"path": "jax", "reason": reason}


def _part(kernel: str, field: str, idle: str | None, derivative: bool) -> dict:
    """The path of one iteration whose setting ``field`` is ``kernel``; ``idle``: why
    the kernel has no part in it whatever the setting (None: it may run there)."""
    if kernel not in _kernel.KERNELS:
        raise ValueError(f"{field}: got {kernel!r}, allowed {_kernel.KERNELS}")
    if kernel == "jax":
        return _jax(f"{field} = 'jax'")
    if idle is not None:
        return _jax(idle)
    if kernel == "auto" and jax.default_backend() != "cpu":
        return _jax(f"the default JAX backend is {jax.default_backend()!r}: the kernel "
                    "runs on the CPU only")
    st = status()
    if st["path"] != "ffi":
        if kernel == "ffi":
            return {"path": "unavailable", "reason": f"{field} = 'ffi' but the CPU kernel "
                                                     f"is not available: {st['reason']}"}
        return _jax(f"the CPU kernel is not available: {st['reason']}")
    return _jax(DERIVATIVE_REASON) if derivative else _ffi(st)


def solve_path(ipm: IPMConfig, derivative: bool = False) -> dict:
    """The path of the solve's iteration loop under ``ipm``."""
    idle = (None if ipm.loop == "while" else
            f"IPMConfig.loop = {ipm.loop!r} (the kernel runs loop = 'while' only)")
    return _part(ipm.kernel, "IPMConfig.kernel", idle, derivative)


def track_path(track: TrackConfig, derivative: bool = False) -> dict:
    """The path of the tracking step's Newton steps under ``track``."""
    idle = (None if track.iterations > 0 or track.recentre > 0 else
            "no Newton steps (TrackConfig.iterations = recentre = 0)")
    return _part(track.kernel, "TrackConfig.kernel", idle, derivative)


def describe(ipm: IPMConfig, track: TrackConfig | None = None,
             derivative: bool = False) -> dict:
    """The path of a run whose solves use ``ipm`` and whose tracking steps (None: it
    takes none) use ``track``, with its :func:`label`; ``derivative``: a forward-mode
    derivative run."""
    solve = solve_path(ipm, derivative)
    out = dict(solve)
    if track is not None:
        tr = track_path(track, derivative)
        if label(tr) != label(solve):
            out = {"path": "mixed", "solve": solve, "track": tr}
        elif tr.get("reason") != solve.get("reason"):
            out["reason"] = f"{solve['reason']}; {tr['reason']}"
    out["label"] = label(out)
    return out


def label(path: dict | None) -> str:
    """The compact form of a path for a table row: ``"ffi/avx2x4"`` (the kernel built
    for AVX2, 4 doubles a vector), ``"jax"``, ``"unavailable"``,
    ``"solve=ffi/avx2x4,track=jax"``; ``"unknown"`` for None."""
    if not path:
        return "unknown"
    p = path.get("path")
    if p == "ffi":
        return f"ffi/{path.get('isa')}x{path.get('lanes')}"
    if p == "mixed":
        return f"solve={label(path.get('solve'))},track={label(path.get('track'))}"
    return str(p)


__all__ = ["DERIVATIVE_REASON", "build", "describe", "label", "solve_path", "status",
           "track_path"]
