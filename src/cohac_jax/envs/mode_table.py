"""Mode tables: the physics parameters of each hidden mode, as a user writes them and as the envs use them.

A mode table maps physical parameters of an env to one entry per mode:

    [env.mode_table]            # a preset; or --set env.mode_table.length=[0.5,1.0]
    length = [0.5, 1.0]
    damping = [0.1, 0.1]

Parameters a table leaves out keep the env's own value in every mode. The named mode sets (`stationary`,
`torque_sign`, `mass`, ...) are tables too (`NAMED`). `resolve` validates a table on the host (an unknown
parameter, lists of different lengths, a value out of its physical range: a ConfigError naming the field) and
returns a `ModeTable`: hashable, so the compiled programs take it as a static argument. This module imports
no simulator, so configs validate without loading MJX. docs/envs.md explains each range.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Param:
    """One physical parameter: its env default, allowed range and how many numbers one mode's entry holds."""

    default: float | tuple[float, ...]
    lo: float
    hi: float
    lo_open: bool = False
    size: int = 1  # numbers per mode: 1 (a scalar) or a list (the ant's per-leg signs)
    sign: bool = False  # exactly -1 or +1
    unit: str = ""
    doc: str = ""

    def allowed(self) -> str:
        if self.sign:
            what = "-1 or 1"
        else:
            what = f"a number in {'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}]" + (
                f" {self.unit}" if self.unit else ""
            )
        return what if self.size == 1 else f"a list of {self.size} values, each {what}"

    def ok(self, v: Any) -> bool:
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            return False
        if self.sign:
            return v in (-1, 1)
        return (v > self.lo if self.lo_open else v >= self.lo) and v <= self.hi


# legs 1 to 4 of the ant as its MJCF names them (actuators hip_k and ankle_k drive leg k)
LEGS = ("front_left_leg", "front_right_leg", "back_leg", "right_back_leg")

PARAMS: dict[str, dict[str, Param]] = {
    "pendulum": {
        "mass": Param(1.0, 0.01, 1000.0, unit="kg", doc="point mass at the pole's tip"),
        "length": Param(0.5, 0.01, 10.0, unit="m", doc="pole length"),
        "damping": Param(0.1, 0.0, 100.0, unit="N m s/rad", doc="hinge damping"),
        "gravity": Param(9.81, 0.0, 100.0, unit="m/s^2", doc="gravitational acceleration"),
        "torque_sign": Param(1.0, -1.0, 1.0, sign=True, doc="sign applied to the torque"),
    },
    "ant_reacher": {
        "torque_sign": Param(1.0, -1.0, 1.0, sign=True, doc="sign applied to all 8 actuators"),
        "leg_sign": Param(
            (1.0,) * 4, -1.0, 1.0, size=4, sign=True, doc=f"sign of each leg's 2 actuators, legs {list(LEGS)}"
        ),
        "mass_scale": Param(1.0, 0.1, 10.0, doc="factor on every ant body's mass and inertia"),
        "friction": Param(1.0, 0.05, 5.0, doc="sliding friction coefficient of every geom"),
        "gravity": Param(9.81, 0.0, 30.0, unit="m/s^2", doc="gravitational acceleration"),
    },
}

# The named mode sets: tables of their own (only the parameters that differ from the env's defaults)
NAMED: dict[str, dict[str, dict[str, tuple]]] = {
    "pendulum": {
        "stationary": {"mass": (1.0,)},
        "torque_sign": {"torque_sign": (1.0, -1.0)},  # thesis 5.1.1: the second mode inverts the actions
        "mass": {"mass": (1.0, 0.1, 50.0)},  # thesis 5.1.1: three masses
    },
    "ant_reacher": {
        "stationary": {"torque_sign": (1.0,)},
        "torque_sign": {"torque_sign": (1.0, -1.0)},  # normal, inverted torques
    },
}

CUSTOM = "custom"  # EnvConfig.modes of a config whose modes a user table defines


class ModeTableError(ValueError):
    """A mode table that cannot be used (a ValueError; config.py raises it as a ConfigError)."""


@dataclass(frozen=True)
class ModeTable:
    """A validated table: `columns` holds every parameter of the env (defaults filled in), in `PARAMS` order,
    each with one value per mode (a float, or a tuple for a list parameter). `name`: the named set, or
    "custom"; it does not take part in equality, so equal physics share one compiled program."""

    env: str
    columns: tuple[tuple[str, tuple], ...]
    name: str = field(default=CUSTOM, compare=False)

    @property
    def n_modes(self) -> int:
        return len(self.columns[0][1])

    def column(self, param: str) -> tuple:
        return dict(self.columns)[param]

    def to_dict(self) -> dict[str, list]:
        """The full table, JSON-ready (lists)."""
        return {k: [list(v) if isinstance(v, tuple) else v for v in vals] for k, vals in self.columns}

    def describe(self, mode: int) -> str:
        """A short label of one mode: the parameters that vary across modes, e.g. 'length 0.5, mass 2'."""
        parts = [
            f"{k} {_fmt(vals[mode])}" for k, vals in self.columns if len(set(vals)) > 1
        ]  # constant columns say nothing about the mode
        return ", ".join(parts) or f"mode {mode}"


def _fmt(v) -> str:
    return "(" + " ".join(f"{x:g}" for x in v) + ")" if isinstance(v, tuple) else f"{v:g}"


def _fail(where: str, value: Any, allowed: str) -> None:
    raise ModeTableError(f"{where} = {value!r} is invalid: allowed {allowed}")


def resolve(env: str, table: Mapping[str, Any] | None = None, named: str | None = None) -> ModeTable:
    """A validated `ModeTable` from a user table (`table`) or a named set (`named`). Errors name the field as
    `EnvConfig.mode_table.<param>`."""
    if env not in PARAMS:
        raise ModeTableError(f"mode table: unknown env '{env}'; allowed: {list(PARAMS)}")
    params = PARAMS[env]
    if table is None:
        if named not in NAMED[env]:
            _fail("EnvConfig.modes", named, f"one of {list(NAMED[env])}, or a [env.mode_table]")
        table, name = NAMED[env][named], named
    else:
        name = CUSTOM
    where = "EnvConfig.mode_table"
    if not isinstance(table, Mapping) or not table:
        _fail(where, table, f"a non-empty table from parameter names {list(params)} to lists, one entry per mode")
    unknown = sorted(set(table) - set(params))
    if unknown:
        raise ModeTableError(f"{where}: unknown parameter(s) {unknown} for env '{env}'; allowed: {list(params)}")
    lengths = {}
    for k, vals in table.items():
        if not isinstance(vals, (list, tuple)) or not vals:
            _fail(f"{where}.{k}", vals, f"a non-empty list, one entry per mode, each {params[k].allowed()}")
        lengths[k] = len(vals)
    if len(set(lengths.values())) > 1:
        raise ModeTableError(f"{where}: lists of different lengths {lengths}; every parameter needs one entry per mode")
    n = next(iter(lengths.values()))
    cols = []
    for k, p in params.items():
        if k not in table:
            cols.append((k, (p.default,) * n))
            continue
        out = []
        for i, v in enumerate(table[k]):
            if p.size > 1:
                ok = isinstance(v, (list, tuple)) and len(v) == p.size and all(p.ok(x) for x in v)
                v = tuple(float(x) for x in v) if ok else v
            else:
                ok = p.ok(v)
                v = float(v) if ok else v
            if not ok:
                _fail(f"{where}.{k}[{i}]", v, f"{p.allowed()} ({p.doc})")
            out.append(v)
        cols.append((k, tuple(out)))
    return ModeTable(env, tuple(cols), name)


def n_modes_of(env_section: Mapping[str, Any]) -> int | None:
    """Number of modes of a config's `env` section as stored in config.json (None when it names neither a
    known set nor a table): for reading results directories without rebuilding the config."""
    table = env_section.get("mode_table")
    if isinstance(table, Mapping) and table:
        first = next(iter(table.values()))
        return len(first) if isinstance(first, (list, tuple)) else None
    sets = NAMED.get(str(env_section.get("name", "pendulum"))) or NAMED["pendulum"]  # an alias ('ant'): same names
    named = sets.get(env_section.get("modes"))
    return None if named is None else len(next(iter(named.values())))
