"""The controller's tunable parameters: ``--params NAME=LOW:HIGH[:log],...`` → a box,
and a point of the box → the study with those values and the engine's controls.

A tunable parameter is a study key the controller's designer chooses and the engine
takes as *data* (:class:`hmc_jax.loops.engine.Controls`), so every candidate of a
generation flies in one compiled program (per-draw controls):

- ``mpc.gamma``, ``mpc.dmax_deg2`` (with ``mpc.disturbance = true``: the mixed H2/H∞
  form), ``mpc.r_weight``, ``mpc.q_weights`` (the three weights set to one value) or
  ``mpc.q_weights[i]`` (one of them);
- ``identifier.ridge`` (the Tikhonov weight, traced in place of the configuration's
  constant: :func:`hmc_jax.models.gray_id.identify`);
- ``model.<channel>.f1``, ``.f2``, ``.g`` (the controller's a-priori model: the value
  held where the identifier does not estimate it, the regularisation target where it
  does), ``.coupling_max``, ``.delta_max_deg`` (the a-priori bounds of m1, m2 and Δ).

Not tunable: what defines the plant or the requirements (``mpc.delta_max_deg``, the
actuator's bound; ``model.<channel>.angle_max_deg``, ``rate_max_deg_s``, which the
requirement table reads), and switches that change the program's structure. The
identifier's window, an integer that sets the program's shapes, is *structural*:
``identifier.window=30|50|100`` tunes it over that stated set, one program per value.

Every value is checked by the study schema itself: a candidate is the study table with
the values written in and validated by :func:`hmc_jax.study.from_dict`, so a value the
schema refuses (``model.alpha.g`` outside ``model.alpha.g_range``, a negative ridge)
is refused at LOW and HIGH before anything runs, with the schema's own words.
"""
from __future__ import annotations

import copy
import math
import re
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import CampaignError, StudyError
from ..study import Study, from_dict

#: the per-channel keys a study may tune (``model.<channel>.<key>``)
CHANNEL_KEYS = ("f1", "f2", "g", "coupling_max", "delta_max_deg")
#: the controller-wide keys (``q_weights[i]`` besides ``q_weights``)
MPC_KEYS = ("gamma", "dmax_deg2", "r_weight", "q_weights")
#: structural keys: a stated set of values, one program each
STRUCTURAL = ("identifier.window",)
_DISTURBANCE_ONLY = ("mpc.gamma", "mpc.dmax_deg2")
_NAME = re.compile(r"^[a-z_]+(\.[a-z_0-9]+)+(\[[0-2]\])?$")


@dataclass(frozen=True)
class Param:
    """One tuned parameter: continuous over [low, high] (``log``: uniform in log), or
    structural over ``choices``."""

    name: str
    low: float = math.nan
    high: float = math.nan
    log: bool = False
    choices: tuple = ()

    @property
    def structural(self) -> bool:
        return bool(self.choices)

    def value(self, y: float) -> float:
        """The value at unit coordinate ``y`` ∈ [0, 1] (the bounds exactly at 0 and 1)."""
        if y <= 0.0 or y >= 1.0:
            return float(self.low if y <= 0.0 else self.high)
        if self.log:
            return float(math.exp(math.log(self.low) + y * (math.log(self.high) - math.log(self.low))))
        return float(self.low + y * (self.high - self.low))

    def coordinate(self, v: float) -> float:
        """The unit coordinate of value ``v`` (clipped into [0, 1])."""
        if self.log:
            y = (math.log(v) - math.log(self.low)) / (math.log(self.high) - math.log(self.low))
        else:
            y = (v - self.low) / (self.high - self.low)
        return min(max(y, 0.0), 1.0)

    def spec(self) -> str:
        if self.structural:
            return f"{self.name}=" + "|".join(str(c) for c in self.choices)
        return f"{self.name}={self.low:g}:{self.high:g}" + (":log" if self.log else "")


def allowed(study: Study) -> list[str]:
    """Every tunable name of ``study`` (for the refusal of another)."""
    names = [f"mpc.{k}" for k in MPC_KEYS] + [f"mpc.q_weights[{i}]" for i in range(3)]
    if not study.mpc.disturbance:
        names = [n for n in names if n not in _DISTURBANCE_ONLY]
    names.append("identifier.ridge")
    names += [f"model.{ch}.{k}" for ch in study.channels for k in CHANNEL_KEYS]
    return names + list(STRUCTURAL)


def parse(spec: str, study: Study, table: dict) -> tuple[Param, ...]:
    """The parameters of ``--params`` ``spec`` (``NAME=LOW:HIGH[:log]`` or
    ``NAME=V1|V2|...`` for a structural one, comma-separated), each checked against
    ``study`` (its ``table`` as parsed): CampaignError naming the parameter and what is
    allowed."""
    if not isinstance(spec, str) or not spec.strip():
        raise CampaignError("--params = '': give NAME=LOW:HIGH[:log] (comma-separated), "
                            f"NAME one of {', '.join(allowed(study))}")
    out: list[Param] = []
    for item in (s.strip() for s in spec.split(",")):
        if "=" not in item:
            raise CampaignError(f"--params {item!r}: must be NAME=LOW:HIGH[:log] or "
                                "NAME=V1|V2|... (structural)")
        name, rng = (s.strip() for s in item.split("=", 1))
        ok = allowed(study)
        if name not in ok:
            why = ""
            if name in _DISTURBANCE_ONLY:
                why = " (it acts only in the mixed H2/Hinf form: mpc.disturbance = false here)"
            elif _NAME.match(name) and name.split(".")[0] in ("mpc", "identifier", "model"):
                why = (" (not a parameter of the controller the engine takes as data: the "
                       "plant's, a requirement's or a switch)")
            raise CampaignError(f"--params {name!r}: not a tunable parameter{why}; tunable: "
                                f"{', '.join(ok)}")
        if any(p.name == name for p in out):
            raise CampaignError(f"--params {name!r}: given twice")
        out.append(_param(name, rng, study, table))
    if all(p.structural for p in out):
        raise CampaignError(f"--params {spec!r}: at least one continuous parameter "
                            "(NAME=LOW:HIGH) must be tuned; structural ones alone are a "
                            "campaign each")
    return tuple(out)


def _param(name: str, rng: str, study: Study, table: dict) -> Param:
    where = f"--params {name}={rng}"
    if name in STRUCTURAL:
        try:
            choices = tuple(int(v) for v in rng.split("|"))
        except ValueError:
            raise CampaignError(f"{where}: {name} is structural: give its values as "
                                "integers V1|V2|...") from None
        if len(set(choices)) != len(choices) or not choices:
            raise CampaignError(f"{where}: the values must differ")
        for v in choices:
            _check_value(name, v, table, where)
        own = study_values((Param(name, choices=choices),), study)[name]
        if own not in choices:
            raise CampaignError(f"{where}: the study's own value {own} is not among them; "
                                "the set must hold it (the study's own values are the first "
                                "candidate)")
        return Param(name, choices=choices)
    parts = rng.split(":")
    if len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] != "log"):
        raise CampaignError(f"{where}: must be LOW:HIGH or LOW:HIGH:log")
    try:
        low, high = float(parts[0]), float(parts[1])
    except ValueError:
        raise CampaignError(f"{where}: LOW and HIGH must be numbers") from None
    if not (math.isfinite(low) and math.isfinite(high)):
        raise CampaignError(f"{where}: LOW and HIGH must be finite")
    if not low < high:
        raise CampaignError(f"{where}: LOW = {low:g} must be below HIGH = {high:g}")
    log = len(parts) == 3
    if log and low <= 0:
        raise CampaignError(f"{where}: a log range must be positive (LOW = {low:g} ≤ 0)")
    for v in (low, high):
        _check_value(name, v, table, where)
    p = Param(name, low, high, log)
    if name == "mpc.q_weights" and len(set(study.mpc.q_weights)) > 1:
        raise CampaignError(f"{where}: the study's mpc.q_weights = {list(study.mpc.q_weights)} "
                            "differ, so one value for all three is not the study's own; "
                            "tune mpc.q_weights[0], [1], [2] instead")
    own = study_values((p,), study)[name]
    if not low <= own <= high:
        raise CampaignError(f"{where}: the study's own value {own:g} lies outside "
                            f"[{low:g}, {high:g}]; the range must hold it (the study's "
                            "own values are the first candidate)")
    return p


def _check_value(name: str, v, table: dict, where: str) -> None:
    try:
        from_dict(with_values(table, {name: v}))
    except StudyError as exc:
        raise CampaignError(f"{where}: {v:g} is not allowed by the study: {exc}") from None


def with_values(table: dict, values: dict) -> dict:
    """A copy of the parsed study ``table`` with each ``name → value`` written in."""
    t = copy.deepcopy(table)
    for name, v in values.items():
        index = None
        if name.endswith("]"):
            name, index = name[:-3], int(name[-2])
        *path, key = name.split(".")
        node = t
        for p in path:
            node = node.setdefault(p, {})
        if name == "mpc.q_weights":
            if index is None:
                node[key] = [float(v)] * 3
            else:
                q = list(node.get(key, [1000.0, 1000.0, 1000.0]))
                q[index] = float(v)
                node[key] = q
        elif name in STRUCTURAL:
            node[key] = int(v)
        else:
            node[key] = float(v)
    return t


def candidate_study(table: dict, values: dict) -> Study:
    """The study with ``values`` (name → value) written in, validated."""
    return from_dict(with_values(table, values))


def stack(controls: list, draws: int):
    """Per-draw controls: each candidate's controls repeated for its ``draws`` flights,
    candidate-major (flight j of the batch is candidate j // draws)."""
    return jax.tree_util.tree_map(
        lambda *leaves: jnp.repeat(jnp.stack([jnp.asarray(x) for x in leaves]), draws, axis=0),
        *controls)


def controls_tangent(controls, params: tuple[Param, ...], values: dict, rtol: float = 1e-9):
    """The direction of each continuous parameter in the space of the engine's controls,
    per unit of its coordinate y (``--refine``'s tangents, :func:`hmc_jax.campaign.
    gradients.controls_jacobian`): a :class:`~hmc_jax.loops.engine.Controls` whose leaves
    have a leading axis, one entry per parameter.

    Every tunable parameter enters the controls affinely (settings.channel_settings:
    Wx = diag(q), Wu = [[R]], γ, dmax = d·(π/180)², the prior's mean, scale and bounds,
    the ridge), so its direction is exact from two values of the map ``controls``
    (values → Controls, the candidate's own, schema-validated study): at LOW and HIGH,

        ∂C/∂v = (C(HIGH) − C(LOW)) / (HIGH − LOW),    ∂v/∂y = HIGH − LOW  or  v·ln(HIGH/LOW)

    (``:log``). That the map is affine is checked, not assumed: C at the midpoint must be
    the mean of the two within ``rtol``, or CampaignError names the parameter."""
    cont = [p for p in params if not p.structural]
    dirs = []
    for p in cont:
        lo, hi = ({**values, p.name: v} for v in (p.low, p.high))
        mid = {**values, p.name: 0.5 * (p.low + p.high)}
        c_lo, c_hi, c_mid = (jax.tree_util.tree_map(lambda x: np.asarray(x, float),
                                                    controls(v)) for v in (lo, hi, mid))
        for a, b, m in zip(*(jax.tree_util.tree_leaves(c) for c in (c_lo, c_hi, c_mid))):
            scale = max(float(np.max(np.abs(a), initial=0.0)),
                        float(np.max(np.abs(b), initial=0.0)), 1e-300)
            if not np.allclose(m, 0.5 * (a + b), rtol=0.0, atol=rtol * scale):
                raise CampaignError(f"--refine: parameter {p.name!r} does not enter the "
                                    "controller's data affinely, so its direction cannot "
                                    "be taken from two values; leave it out of --refine")
        dv = (p.high - p.low) if not p.log else values[p.name] * math.log(p.high / p.low)
        dirs.append(jax.tree_util.tree_map(lambda a, b: (b - a) / (p.high - p.low) * dv,
                                           c_lo, c_hi))
    return jax.tree_util.tree_map(lambda *d: jnp.asarray(np.stack(d)), *dirs)


def values_at(params: tuple[Param, ...], y: np.ndarray) -> dict:
    """The continuous parameters' values at unit coordinates ``y`` (one per continuous
    parameter, in order)."""
    cont = [p for p in params if not p.structural]
    return {p.name: p.value(float(v)) for p, v in zip(cont, np.asarray(y, float))}


def study_values(params: tuple[Param, ...], study: Study) -> dict:
    """The study's own value of each parameter."""
    out = {}
    for p in params:
        name, index = p.name, None
        if name.endswith("]"):
            name, index = name[:-3], int(name[-2])
        node = study
        for part in name.split("."):
            node = getattr(node, part)
        if name == "mpc.q_weights":  # one value for all three: parse refuses unequal ones
            node = node[index if index is not None else 0]
        out[p.name] = float(node) if not p.structural else int(node)
    return out


__all__ = ["CHANNEL_KEYS", "MPC_KEYS", "STRUCTURAL", "Param", "allowed", "candidate_study",
           "controls_tangent", "parse", "stack", "study_values", "values_at", "with_values"]
