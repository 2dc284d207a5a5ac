"""One problem type and one validator for both backends of the LMI step.

:func:`validate` checks the arguments of :func:`hmc_jax.lmi.robust_gain` (shapes,
finiteness, positivity, the arguments that come together) once, for the cvxpy
reference backend (one problem) and the JAX backend (leading batch axes of ``x``), and
returns a :class:`Problem` of float64 arrays broadcast to ``(*batch, ...)``: ``jnp``
arrays by default (they may be tracers under ``jit``), numpy arrays with ``xp=np``, the
cvxpy path's choice (the same checks and messages, without a JAX dispatch per
argument: converting through ``jnp`` cost about 5 ms a solve there).
:func:`validate_numpy` is that numpy reading with the shape logic done once per
structure (which arguments are given, and their shapes), as a closed loop calls it
with the same structure at every step.
Every failure raises :class:`hmc_jax.errors.LMIInputError` naming the argument, what
was received and what is allowed.
"""
from __future__ import annotations

from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import LMIInputError


class Problem(NamedTuple):
    """One LMI step's data in the caller's units (optional parts ``None``); with leading
    batch axes on every field when validated for a batch."""

    A: Any  # (L, n, n) polytope vertices
    B: Any  # (L, n, m)
    x: Any  # (n,) current state
    Wx: Any  # (p, n) state weight
    Wu: Any  # (q, m) input weight
    Bd: Any = None  # (n, nd)   with gamma, dmax
    gamma: Any = None  # ()
    dmax: Any = None  # ()
    umax: Any = None  # (m,)
    C: Any = None  # (r, n)     with ymax
    ymax: Any = None  # (r,)


def check_margin(margin) -> float:
    """The LMI margin as a float >= 0 (LMIInputError otherwise)."""
    try:
        m = np.asarray(margin, dtype=float)
    except (TypeError, ValueError):
        raise LMIInputError(f"margin: must be a scalar >= 0, got {margin!r}") from None
    if m.ndim != 0 or not m >= 0:
        raise LMIInputError(f"margin: must be a scalar >= 0, got {margin!r}")
    return float(m)


def as_numpy(prob: Problem) -> Problem:
    """The same problem as float64 numpy arrays (the cvxpy backend's input)."""
    return Problem(*(None if v is None else np.asarray(v, dtype=np.float64) for v in prob))


def _is_concrete(a) -> bool:
    return not isinstance(a, jax.core.Tracer)


def _arr(name: str, value, xp=jnp):
    if value is None and xp is np:  # np.asarray(None, float) is NaN; jnp refuses it
        raise LMIInputError(f"{name}: expected a real array, got None (None is not a "
                            "valid value)")
    try:
        a = xp.asarray(value, dtype=xp.float64)
    except (TypeError, ValueError) as exc:
        raise LMIInputError(f"{name}: expected a real array, got {value!r} ({exc})") from exc
    if _is_concrete(a) and not bool(xp.all(xp.isfinite(a))):
        raise LMIInputError(f"{name}: all entries must be finite, got {np.asarray(a)!r}")
    return a


def _positive(name: str, a) -> None:
    if _is_concrete(a) and not bool((a > 0).all()):
        raise LMIInputError(f"{name}: every entry must be > 0, got {np.asarray(a)!r}")


def _shape_error(name, a, allowed) -> LMIInputError:
    return LMIInputError(f"{name}: got shape {tuple(a.shape)}, allowed {allowed}")


def _vertices(name, a, nb: int, core: tuple, allowed: str):
    """``a`` as ``(*b, L, *core)``: shared ``core``-shaped, ``(*b, *core)`` or ``(*b, L, *core)``."""
    if a.ndim == len(core) and nb > 0:
        a = a[(None,) * nb]
    if a.ndim == nb + len(core):
        a = a[..., None, :, :]
    if a.ndim != nb + 1 + len(core) or a.shape[nb + 1 :] != core or a.shape[nb] < 1:
        raise _shape_error(name, a, allowed)
    return a


def _matrix(name, a, nb: int, rows: Optional[int], cols: int, allowed: str):
    """A per-instance or shared 2-D matrix as ``(*b, rows, cols)``."""
    if a.ndim == 2 and nb > 0:
        a = a[(None,) * nb]
    if a.ndim != nb + 2 or a.shape[-1] != cols or (rows is not None and a.shape[-2] != rows) \
            or a.shape[-2] < 1:
        raise _shape_error(name, a, allowed)
    return a


def _bound(name, a, nb: int, batch: tuple, size: int, what: str, xp=jnp):
    """``umax``/``ymax`` as ``(*b, size)``: a scalar or ``(size,)`` (shared; this
    reading wins when ``batch == (size,)``), ``(*batch, size)`` or ``(*batch, 1)``, or
    ``batch``-shaped (one bound for every entry of an instance)."""
    if a.ndim == 0:
        a = a * xp.ones(size)
    if a.shape == (size,):
        return a[(None,) * nb] if nb else a
    if nb and a.ndim == nb + 1 and a.shape[-1] in (size, 1):
        return a * xp.ones(size)
    if nb and a.ndim == nb:
        return a[..., None] * xp.ones(size)
    raise _shape_error(name, a, f"a scalar, ({size},) ({what}), (*batch,), (*batch, {size}) "
                       f"or (*batch, 1) with batch = {batch}")


def _scalar(name, a, nb: int, batch: tuple):
    if a.ndim == 0:
        return a[(None,) * nb] if nb else a
    if a.ndim != nb or nb == 0:
        raise _shape_error(name, a, f"a scalar or {batch}")
    return a


def validate(A, B, x, Wx, Wu, Bd=None, gamma=None, dmax=None, umax=None, C=None, ymax=None,
             *, xp=jnp):
    """The checked :class:`Problem`, every field broadcast to ``(*batch, ...)``:
    ``(problem, batch)``, ``batch`` the leading axes of ``x`` (``()`` for one problem).

    Single matrices are promoted to one vertex; a single ``A`` or ``B`` is shared by
    every vertex of the other; scalar weights mean ``W·I``; scalar bounds are shared by
    every input (output row). Values are checked where they are concrete (not under
    ``jit``): finite, ``gamma, dmax, umax, ymax > 0``, not both weights zero.
    ``xp``: the array module of the result, ``jax.numpy`` or ``numpy``.
    """
    x = _arr("x", x, xp)
    if x.ndim < 1 or x.shape[-1] < 1:
        raise _shape_error("x", x, "(n,) or (*batch, n)")
    batch, nb, n = tuple(x.shape[:-1]), x.ndim - 1, x.shape[-1]
    A = _arr("A", A, xp)
    if nb == 0 and A.ndim in (2, 3) and A.shape[-1] == A.shape[-2] and A.shape[-1] != n:
        # one problem: a well-formed A fixes the state dimension, the mismatch is x's
        # (with batch axes x fixes both the batch and n, and A is checked against it)
        raise _shape_error("x", x, f"({A.shape[-1]},) or (*batch, {A.shape[-1]}), the "
                           f"state dimension of A")
    A = _vertices("A", A, nb, (n, n), f"({n}, {n}), (*batch, {n}, {n}) or "
                  f"(*batch, L, {n}, {n}) with batch = {batch}")
    B = _arr("B", B, xp)
    if nb == 0 and B.ndim == 1 and B.shape[0] == n:
        B = B[:, None]
    if B.ndim < 2 or B.shape[-2] != n or B.shape[-1] < 1:
        raise _shape_error("B", B, f"({n}, m), (*batch, {n}, m) or (*batch, L, {n}, m)")
    m = B.shape[-1]
    B = _vertices("B", B, nb, (n, m), f"({n}, m), (*batch, {n}, m) or (*batch, L, {n}, m)"
                  f" with batch = {batch}")
    LA, LB = A.shape[nb], B.shape[nb]
    if LA != LB and 1 not in (LA, LB):
        raise LMIInputError(f"B: got {LB} vertices but A has {LA}; allowed the same "
                            "number, or one of them single (it is then shared)")
    L = max(LA, LB)
    Wx, Wu = _arr("Wx", Wx, xp), _arr("Wu", Wu, xp)
    if Wx.ndim == 0:
        Wx = Wx * xp.eye(n)
    if Wu.ndim == 0:
        Wu = Wu * xp.eye(m)
    Wx = _matrix("Wx", Wx, nb, None, n, f"a scalar, (p, {n}) or (*batch, p, {n})")
    Wu = _matrix("Wu", Wu, nb, None, m, f"a scalar, (q, {m}) or (*batch, q, {m})")
    if _is_concrete(Wx) and _is_concrete(Wu) and not bool(
            xp.all(xp.any(Wx != 0, axis=(-2, -1)) | xp.any(Wu != 0, axis=(-2, -1)))):
        raise LMIInputError("Wx, Wu: both are zero; at least one weight must be nonzero")

    given = {"Bd": Bd is not None, "gamma": gamma is not None, "dmax": dmax is not None}
    if any(given.values()) and not all(given.values()):
        missing = [k for k, v in given.items() if not v]
        raise LMIInputError(f"{', '.join(missing)}: missing; Bd, gamma and dmax must be "
                            "given together")
    if Bd is not None:
        Bd = _arr("Bd", Bd, xp)
        if Bd.ndim == 1 and Bd.shape[0] == n:
            Bd = Bd[:, None]
        Bd = _matrix("Bd", Bd, nb, n, Bd.shape[-1] if Bd.ndim else 0,
                     f"({n},), ({n}, nd) or (*batch, {n}, nd)")
        gamma = _scalar("gamma", _arr("gamma", gamma, xp), nb, batch)
        dmax = _scalar("dmax", _arr("dmax", dmax, xp), nb, batch)
        _positive("gamma", gamma)
        _positive("dmax", dmax)
    if umax is not None:
        umax = _bound("umax", _arr("umax", umax, xp), nb, batch, m, "one bound per input", xp)
        _positive("umax", umax)
    if (C is None) != (ymax is None):
        raise LMIInputError(f"{'ymax' if ymax is None else 'C'}: missing; C and ymax must "
                            "be given together")
    if C is not None:
        C = _arr("C", C, xp)
        if C.ndim == 1:
            C = C[None]
        C = _matrix("C", C, nb, None, n, f"({n},), (r, {n}) or (*batch, r, {n})")
        ymax = _bound("ymax", _arr("ymax", ymax, xp), nb, batch, C.shape[-2],
                      "one bound per row of C", xp)
        _positive("ymax", ymax)

    def full(a, core_nd):
        return None if a is None else xp.broadcast_to(a, batch + a.shape[a.ndim - core_nd:])

    A = xp.broadcast_to(A, A.shape[:nb] + (L, n, n))
    B = xp.broadcast_to(B, B.shape[:nb] + (L, n, m))
    try:
        prob = Problem(
            A=full(A, 3), B=full(B, 3), x=x, Wx=full(Wx, 2), Wu=full(Wu, 2),
            Bd=full(Bd, 2), gamma=full(gamma, 0), dmax=full(dmax, 0), umax=full(umax, 1),
            C=full(C, 2), ymax=full(ymax, 1))
    except ValueError as exc:  # leading axes that do not broadcast against x's
        raise LMIInputError(f"batch axes: {exc}; the leading axes of every argument must "
                            f"broadcast against x's batch shape {batch}") from exc
    return prob, batch




#: The shape logic of :func:`validate` for one numpy problem, once per structure: the
#: arguments' shapes (None for an absent one) -> the shape of each Problem field.
_SHAPES: dict[tuple, tuple] = {}
_POSITIVE = ("gamma", "dmax", "umax", "ymax")


def validate_numpy(A, B, x, Wx, Wu, Bd=None, gamma=None, dmax=None, umax=None, C=None,
                   ymax=None):
    """:func:`validate` with ``xp=np`` (the cvxpy backend), its shape logic run once per
    structure.

    Which arguments are given and their shapes decide every shape check and every
    reshape of :func:`validate`, so a structure seen before needs only the checks of
    values (finite; ``gamma, dmax, umax, ymax > 0``; not both weights zero) and the
    recorded reshapes: a single vertex or shared matrix broadcast, a vector ``B``/``Bd``
    as a column, a scalar weight ``W`` as ``W·I``. Anything else (a new structure, a
    value that fails, an argument numpy cannot convert) goes through :func:`validate`
    itself, which raises its own message. Same result, same errors.
    """
    args = (A, B, x, Wx, Wu, Bd, gamma, dmax, umax, C, ymax)
    try:
        arrs = [None if v is None else np.asarray(v, dtype=np.float64) for v in args]
    except (TypeError, ValueError):
        arrs = None
    key = None if arrs is None else tuple(None if a is None else a.shape for a in arrs)
    shapes = _SHAPES.get(key)
    if shapes is not None and _values_ok(arrs):
        return Problem(*(None if a is None else _reshaped(f, a, t)
                         for f, a, t in zip(Problem._fields, arrs, shapes))), ()
    prob, batch = validate(*args, xp=np)
    if key is not None and batch == ():
        _SHAPES[key] = tuple(None if p is None else p.shape for p in prob)
    return prob, batch


def _values_ok(arrs) -> bool:
    """The value checks of :func:`validate` for one problem (True: all pass)."""
    if not all(np.isfinite(a).all() for a in arrs if a is not None):
        return False
    named = dict(zip(Problem._fields, arrs))
    if any(named[k] is not None and not (named[k] > 0).all() for k in _POSITIVE):
        return False
    return bool(named["Wx"].any() or named["Wu"].any())


def _reshaped(field: str, a, shape: tuple):
    """``a`` as :func:`validate` reshapes it to ``shape`` (one problem)."""
    if a.ndim == 0 and field in ("Wx", "Wu"):
        return a * np.eye(shape[-1])
    if a.ndim == 1 and shape[-2:] == (a.shape[0], 1):  # B or Bd given as a vector
        a = a[:, None]
    return np.broadcast_to(a, shape)
