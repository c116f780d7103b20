"""Experiment presets: one small TOML file per thesis figure, in the package data `cohac_jax/assets/presets/`.

A preset names the agents (or labelled variants) it compares and the config sections they share;
its `[smoke]` table holds the overrides of its tiny variant, listed as `<name>-smoke` (a smoke variant trains
in at most 3 minutes on a 2-core CPU, `docs/results/smoke_presets.json`; a preset whose tiny variant takes longer
names it `[tiny]`, listed as `<name>-tiny` instead), and its optional `[cpu]` table those of its CPU-size variant
(the thesis protocol with a smaller agent), listed as `<name>-cpu`. Keys are checked strictly: an unknown key
is an error that names it and lists the allowed ones.

    figure = "5.3"
    title = "Pendulum, 2 modes: CoHAC vs baselines"
    agents = ["cohac", "hac", "ddpg", "flat_cohac"]
    seeds = [0, 1, 2, 3, 4]
    [env]
    modes = "torque_sign"
    [variants.cohac_mlp]            # optional: label -> agent + its own section overrides
    agent = "cohac"
    detector = { hidden = [128, 128, 128] }
    [smoke]                         # overrides for the smoke variant (same sections)
    protocol = { episodes = 20 }

Modes of one's own: `[env.mode_table]` (one list entry per mode, e.g. `length = [0.5, 1.0]`) in place of
`modes`; on the command line `--set env.mode_table.length=[0.5,1.0]` (each such override adds a parameter
to the table it builds, which replaces the preset's named set). A layer (variant, smoke) that gives one of
`modes` / `mode_table` replaces the other from the layers below it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from cohac_jax.config import ConfigError, EnvConfig, HacConfig
from cohac_jax.detector.config import DetectorConfig
from cohac_jax.experiment import brax_agents as brax_baselines
from cohac_jax.experiment.config import ExperimentConfig, ProtocolConfig

SECTIONS = {"env": EnvConfig, "hac": HacConfig, "detector": DetectorConfig, "protocol": ProtocolConfig}
# [brax]: the brax_sac / brax_ppo agents' own section (`experiment.brax_agents.BraxConfig`); the other agents ignore it
OVERRIDABLE = {**SECTIONS, "brax": brax_baselines.BraxConfig}
TOP_KEYS = {"figure", "title", "agents", "seeds", "moduled_level", "variants", "smoke", "tiny", "cpu", *OVERRIDABLE}
VARIANT_KEYS = {"agent", "moduled_level", *OVERRIDABLE}
SMOKE_KEYS = {"seeds", "agents", "title", *OVERRIDABLE}
VARIANT_TABLES = ("smoke", "tiny", "cpu")  # name suffix "-<table>" -> the preset with that table's overrides


def preset_dir() -> Path:
    """Where the preset files live: $COHAC_PRESETS, else the package's assets/presets (package data)."""
    env = os.environ.get("COHAC_PRESETS")
    return Path(env) if env else Path(str(resources.files("cohac_jax") / "assets" / "presets"))


@dataclass(frozen=True)
class Preset:
    name: str
    figure: str
    title: str
    runs: tuple[tuple[str, ExperimentConfig], ...]  # (label, config) per compared agent or variant

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "figure": self.figure,
            "title": self.title,
            "runs": {label: cfg.to_dict() for label, cfg in self.runs},
        }


def _check_keys(where: str, d: dict, allowed: set[str]) -> None:
    unknown = sorted(set(d) - allowed)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")


def _section(name: str, overrides: dict) -> Any:
    return _section_of(SECTIONS[name], name, overrides)


def _section_of(cls: type, name: str, overrides: dict) -> Any:
    fields = {f.name for f in dataclasses.fields(cls)}
    if not isinstance(overrides, dict):
        raise ConfigError(f"[{name}] must be a table of fields, got {overrides!r}")
    _check_keys(f"[{name}]", overrides, fields)
    conv = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
    return cls(**conv)


def _merge(*dicts: dict) -> dict:
    out: dict = {}
    for d in dicts:
        for k, v in d.items():
            if k == "env" and isinstance(v, dict) and isinstance(out.get(k), dict):
                out[k] = _without_other_modes(out[k], v)
            out[k] = {**out.get(k, {}), **v} if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _without_other_modes(below: dict, layer: dict) -> dict:
    """`below` without the mode definition (`modes` or `mode_table`) that `layer` replaces by giving the other."""
    for given, other in (("mode_table", "modes"), ("modes", "mode_table")):
        if given in layer and other not in layer:
            below = {k: v for k, v in below.items() if k != other}
    return below


def from_dict(name: str, d: dict, smoke: bool = False, variant: str | None = None) -> Preset:
    """Build (and validate) a preset from its parsed TOML; `variant` names an override table ("smoke", "cpu")."""
    _check_keys(f"preset '{name}'", d, TOP_KEYS)
    variant = "smoke" if smoke else variant
    if variant is not None:
        if variant not in VARIANT_TABLES:
            raise ConfigError(f"preset '{name}': unknown variant '{variant}'; allowed: {list(VARIANT_TABLES)}")
        if variant != "smoke" and variant not in d:
            raise ConfigError(f"preset '{name}' has no [{variant}] table")
        if variant == "smoke" and "tiny" in d:
            raise ConfigError(f"preset '{name}': its tiny variant trains for minutes: it is '{name}-tiny', not -smoke")
        s = d.get(variant, {})
        _check_keys(f"preset '{name}' [{variant}]", s, SMOKE_KEYS)
        d = _merge(d, s)
    agents = list(d.get("agents", []))
    variants = d.get("variants", {})
    if not agents and not variants:
        raise ConfigError(f"preset '{name}': needs 'agents' or [variants.*]")
    seeds = tuple(d.get("seeds", (0, 1, 2, 3, 4)))
    base = {k: d.get(k, {}) for k in OVERRIDABLE}
    specs = [(a, {"agent": a}) for a in agents] + list(variants.items())
    runs = []
    for label, spec in specs:
        _check_keys(f"preset '{name}' variant '{label}'", spec, VARIANT_KEYS)
        merged = _merge(base, {k: spec[k] for k in OVERRIDABLE if k in spec})
        brax = _section_of(brax_baselines.BraxConfig, "brax", merged.get("brax", {}))  # validated for every agent
        if spec.get("agent", label) in brax_baselines.BRAX_AGENTS:
            env, protocol = (_section(k, merged.get(k, {})) for k in ("env", "protocol"))
            cfg = brax_baselines.BraxExperimentConfig(spec.get("agent", label), env, protocol, brax, seeds)
            runs.append((label, cfg))
            continue
        if "env" in merged and "name" not in merged["env"]:
            merged["env"] = {"name": "pendulum", **merged["env"]}
        env_name = merged.get("env", {}).get("name", "pendulum")
        hac_defaults = dataclasses.asdict(HacConfig.for_env(env_name))
        merged["hac"] = {**hac_defaults, **merged.get("hac", {})}
        sections = {k: _section(k, merged.get(k, {})) for k in SECTIONS}
        cfg = ExperimentConfig(
            agent=spec.get("agent", label),
            seeds=seeds,
            moduled_level=spec.get("moduled_level", d.get("moduled_level", 0)),
            **sections,
        )
        runs.append((label, cfg))
    suffix = f"-{variant}" if variant else ""
    return Preset(name + suffix, str(d.get("figure", "")), str(d.get("title", name)), tuple(runs))


def load_file(path: str | Path, smoke: bool = False, variant: str | None = None) -> Preset:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"preset file not found: {path}")
    try:
        d = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"preset file {path} is not valid TOML: {e}") from e
    return from_dict(path.stem, d, smoke, variant)


def _has_table(path: Path, table: str) -> bool:
    try:
        return table in tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError:
        return False  # reported when the preset itself is loaded


def names() -> list[str]:
    """Every preset name: each figure's preset, its '-smoke' (or '-tiny') variant, its '-cpu' variant if any."""
    files = sorted(preset_dir().glob("*.toml"))
    return [
        n
        for f in files
        for n in (
            f.stem,
            f.stem + ("-tiny" if _has_table(f, "tiny") else "-smoke"),
            *([f.stem + "-cpu"] if _has_table(f, "cpu") else []),
        )
    ]


def get(name: str) -> Preset:
    """A preset by name (`fig5_3`, `fig5_3-smoke`, `fig5_3-cpu`, ...) or by path to a TOML file."""
    if name.endswith(".toml") or os.sep in name:
        return load_file(name)
    variant = next((v for v in VARIANT_TABLES if name.endswith("-" + v)), None)
    stem = name[: -len(variant) - 1] if variant else name
    path = preset_dir() / f"{stem}.toml"
    if not path.exists() or (variant and variant != "smoke" and not _has_table(path, variant)):
        raise ConfigError(f"unknown preset '{name}'; available: {names()}")
    return load_file(path, variant=variant)


def parse_override(text: str) -> tuple[str, str, Any]:
    """'detector.alpha=0.1' -> ('detector', 'alpha', 0.1). Values parse as JSON, else as strings."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise ConfigError(f"override '{text}': expected SECTION.FIELD=VALUE, e.g. detector.alpha=0.1")
    key, raw = text.split("=", 1)
    section, field = key.strip().split(".", 1)
    field, _, param = field.partition(".")  # env.mode_table.length: one parameter of the table
    if param and (section, field) != ("env", "mode_table"):
        raise ConfigError(f"override '{text}': only env.mode_table takes a sub-field (env.mode_table.PARAM=[...])")
    if section not in OVERRIDABLE:
        raise ConfigError(f"override '{text}': unknown section '{section}'; allowed: {sorted(OVERRIDABLE)}")
    fields = {f.name for f in dataclasses.fields(OVERRIDABLE[section])}
    if field not in fields:
        raise ConfigError(f"override '{text}': unknown field '{section}.{field}'; allowed: {sorted(fields)}")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    if isinstance(value, list):
        value = tuple(value)
    if param:
        value = {param: value}
    return section, field, value


def apply_overrides(cfg: ExperimentConfig, overrides: list[str]) -> ExperimentConfig:
    """Apply SECTION.FIELD=VALUE overrides; every changed section is validated again. `env.mode_table.P=[...]`
    overrides build one table (starting from the config's own table, if any) that replaces a named set. A section
    the agent has not (brax.* for the HAC agents; hac.* and detector.* for brax_sac / brax_ppo) does not apply."""
    tables = []  # (one parameter?, value), applied last and together: a table is checked whole
    for text in overrides:
        section, field, value = parse_override(text)
        if not hasattr(cfg, section):
            continue
        if field == "mode_table":
            tables.append((text.split("=", 1)[0].count(".") == 2, value))
            continue
        cfg = cfg.replace(**{section: getattr(cfg, section).replace(**{field: value})})
    if tables:
        table = dict(cfg.env.mode_table or {})
        for one_param, value in tables:
            table = {**table, **value} if one_param else value
        cfg = cfg.replace(env=cfg.env.replace(mode_table=table))
    return cfg
