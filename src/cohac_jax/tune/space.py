"""The search space and the objectives of `cohac_jax.search`: what a search tunes (population fields ->
optuna distributions) and what it scores, both checked against the base config on the host before anything
compiles."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

from optuna.distributions import BaseDistribution, CategoricalDistribution, FloatDistribution, IntDistribution

from cohac_jax.api import Results
from cohac_jax.config import ConfigError
from cohac_jax.experiment import programs as protocol
from cohac_jax.experiment.config import POPULATION_FIELDS, ExperimentConfig

OBJECTIVES = ("final_success", "auc", "matched_accuracy")
_DETECTOR_OBJECTIVES = ("matched_accuracy",)

Objective = str | Callable[[Results], float]


def parse_space(base: ExperimentConfig, space: Mapping[str, Any]) -> dict[str, BaseDistribution]:
    """`space` -> {POPULATION_FIELDS name: optuna distribution}, validated against `base`.

    Values: an optuna `FloatDistribution` / `IntDistribution` / `CategoricalDistribution` (of numbers), or
    shorthand tuples `(lo, hi)` (uniform) and `(lo, hi, "log")`, which give an IntDistribution for an int
    field (e.g. detector.warmup_windows). Raises ConfigError for unknown or shape-changing names, malformed
    ranges, bounds the config rejects, and detector fields of an agent without a detector."""
    from cohac_jax.experiment.presets import SECTIONS

    if not isinstance(space, Mapping) or not space:
        raise ConfigError(
            f"search space = {space!r} is invalid: allowed a non-empty dict over {list(POPULATION_FIELDS)}"
        )
    known = {f"{s}.{f}" for s, cls in SECTIONS.items() for f in cls.__dataclass_fields__}
    has_detector = protocol.build_agent(base).detector is not None
    out: dict[str, BaseDistribution] = {}
    for name, spec in space.items():
        if name not in POPULATION_FIELDS:
            why = (
                "it changes shapes or the program (set it with --set / config.replace and search it in separate "
                "studies)"
                if name in known
                else "unknown field"
            )
            raise ConfigError(f"search space: {name!r} cannot be searched ({why}); allowed: {list(POPULATION_FIELDS)}")
        if name.startswith("detector.") and not has_detector:
            raise ConfigError(f"search space: {name!r} has no effect: agent {base.agent!r} has no detector")
        section, field = name.split(".", 1)
        current = getattr(getattr(base, section), field)
        dist = _distribution(name, spec, isinstance(current, int) and not isinstance(current, bool))
        values = dist.choices if isinstance(dist, CategoricalDistribution) else (dist.low, dist.high)
        for v in values:
            try:
                base.replace(population=({name: v},))
            except ConfigError as e:
                raise ConfigError(f"search space: {name!r} bound {v!r} is invalid for this config: {e}") from None
        out[name] = dist
    return out


def _distribution(name: str, spec: Any, integer: bool) -> BaseDistribution:
    if isinstance(spec, FloatDistribution) and integer:
        raise ConfigError(f"search space: {name!r} is an int field: use an IntDistribution or int bounds")
    if isinstance(spec, (FloatDistribution, IntDistribution)):
        return spec
    if isinstance(spec, CategoricalDistribution):
        if not all(_is_number(c) and (not integer or isinstance(c, int)) for c in spec.choices):
            kind = "ints" if integer else "numbers"
            raise ConfigError(f"search space: {name!r} choices {spec.choices!r} must all be {kind}")
        return spec
    if isinstance(spec, BaseDistribution):
        raise ConfigError(
            f"search space: {name!r}: {type(spec).__name__} is not supported (FloatDistribution, "
            "CategoricalDistribution of numbers, or (lo, hi[, 'log']))"
        )
    ok = isinstance(spec, (tuple, list)) and len(spec) in (2, 3) and all(_is_number(v) for v in spec[:2])
    if ok and len(spec) == 3 and spec[2] != "log":
        ok = False
    if not ok:
        raise ConfigError(
            f"search space: {name!r} = {spec!r} is invalid: allowed (lo, hi), (lo, hi, 'log') or a distribution"
        )
    lo, hi, log = float(spec[0]), float(spec[1]), len(spec) == 3
    if not lo < hi:
        raise ConfigError(f"search space: {name!r} = {spec!r} is invalid: needs lo < hi")
    if log and lo <= 0:
        raise ConfigError(f"search space: {name!r} = {spec!r} is invalid: a log range needs lo > 0")
    if integer:
        if lo != int(lo) or hi != int(hi):
            raise ConfigError(f"search space: {name!r} = {spec!r} is invalid: an int field needs int bounds")
        return IntDistribution(int(lo), int(hi), log=log)
    return FloatDistribution(lo, hi, log=log)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def objective_fn(base: ExperimentConfig, objective: Objective) -> tuple[str, Callable[[Results], tuple[float, list]]]:
    """(name, fn) with fn(one setting's Results) -> (value, per-seed values); ConfigError if `base` cannot
    produce that objective (no test phase, no detector)."""
    if callable(objective):
        name = getattr(objective, "__qualname__", repr(objective))
        return name, lambda r: (float(objective(r)), [])
    if objective not in OBJECTIVES:
        raise ConfigError(f"objective = {objective!r} is invalid: allowed one of {list(OBJECTIVES)} or a callable")
    if objective in _DETECTOR_OBJECTIVES and protocol.build_agent(base).detector is None:
        raise ConfigError(f"objective {objective!r} needs a detector; agent {base.agent!r} has none")
    if objective in ("final_success", "auc") and base.protocol.test_episodes_per_mode == 0:
        raise ConfigError(f"objective {objective!r} needs test phases; protocol.test_episodes_per_mode is 0")
    return objective, {"final_success": _final_success, "auc": _auc, "matched_accuracy": _matched}[objective]


def _final_success(r: Results) -> tuple[float, list]:
    s = r.summary.get("final_success")
    return (float(s["mean"]), list(s["per_seed"])) if s else (math.nan, [])


def _auc(r: Results) -> tuple[float, list]:
    """Mean over test phases of the mean test success (over modes and episodes), per seed then averaged."""
    if not len(r.tests):
        return math.nan, []
    per_run = r.tests.groupby(["run", "phase"])["success"].mean().groupby("run").mean()
    return float(per_run.mean()), [round(float(v), 4) for v in per_run]


def _matched(r: Results) -> tuple[float, list]:
    s = r.summary.get("detector_matched_accuracy")
    return (float(s["mean"]), list(s["per_seed"])) if s else (math.nan, [])
