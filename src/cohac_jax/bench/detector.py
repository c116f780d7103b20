"""The context detector alone on recorded streams of primitive transitions: a CPU benchmark in minutes.

    cohac detector-bench --streams pendulum/torque_sign:scripted --seeds 100-119 --json runs/bench.json

The streams (a behaviour policy's transitions in the protocol's shape, cached on disk per spec and seed) come
from `bench.streams`; its public names are importable from here too. The detector is the tracker
`make_agent` builds for a detector config (any kind), run with its own jitted `observe` / `maybe_update`
exactly as `hac.acting.collect` calls them, vmapped over settings x seeds: settings that differ only in traced
hyper-parameters share one program.

Every setting runs in two arms: `known` (max_modules = known_modes = the stream's modes, as fig5_3) and
`open` (max_modules = 5, known_modes unset, thesis 5.4.1); `one` (a single module that keeps adapting, on request)
is the baseline of a drift. Metrics per (setting, seed), from the trace of the
active module after every valid step:
  matched accuracy (Hungarian), switch delay in windows (median and max over the stream's mode changes;
  inf where the new mode is never shown) and in steps (median; for streams that switch inside episodes),
  premature spawns (a module first used inside a mode block whose mode already has one: the initial module
  belongs to the first block's mode), modules used, false switches per 10^5 steps (`metrics.false_switches`).
On a drifting stream (`StreamSpec.drift`; its modes the nearest table entries) also: the drifting parameter's
range each module covers (10th to 90th percentile of the values where it is active) and the range over the
modules used, and the active module's prediction error (the detector's loss of its last closed window, averaged
over the steps).
"""

from __future__ import annotations

import dataclasses
import json
import re
import time
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from cohac_jax import metrics
from cohac_jax.bench.streams import (
    Stream,
    StreamSpec,
    make_stream,
)
from cohac_jax.config import ConfigError, HacConfig
from cohac_jax.detector.config import HYPER_FIELDS, THESIS, DetectorConfig
from cohac_jax.detector.cusum import HYPER_FIELDS as CUSUM_HYPER_FIELDS
from cohac_jax.envs import make_env

PyTree = Any
ARMS = ("known", "open")
ALL_ARMS = (*ARMS, "one")  # `one`: asked for by name (`--arms known,open,one`)
OPEN_MAX_MODULES = 5
DEFAULT_STREAMS = ("pendulum/torque_sign:random", "pendulum/torque_sign:scripted", "pendulum/mass:scripted")


# ----------------------------------------------------------------------------------------------
# The detector on streams
# ----------------------------------------------------------------------------------------------
def make_tracker(env_name: str, cfg: DetectorConfig, n_modes: int):
    """The tracker training would use for `cfg` (whatever its kind): the cohac agent's, built by `make_agent`."""
    from cohac_jax.experiment.agents import make_agent

    env = make_env(env_name)
    return make_agent("cohac", env, HacConfig(levels=2), cfg, n_modes).detector


def _static(cfg: DetectorConfig) -> DetectorConfig:
    """The shape-determining part (traced fields at their defaults), as `ExperimentConfig.static_config`."""
    d0 = DetectorConfig()
    return cfg.replace(**{f: getattr(d0, f) for f in HYPER_FIELDS + CUSUM_HYPER_FIELDS})


@partial(jax.jit, static_argnums=(0, 1))
def _trace(tracker, end_update: bool, states, run_seed: jax.Array, keys: jax.Array, xs):
    """Every run's active module after each step of its stream; runs = leading axis of `states`, each run
    reading stream `run_seed[r]`. As in `hac.acting.collect`, windows close under a batch-level `cond` (a vmapped
    cond would run the window step on every step). `end_update`: close the window at episode ends too."""
    observe = jax.vmap(lambda s, o, a, o2, v: tracker.observe(s, o, a, o2, v, True))
    update = jax.vmap(tracker.update)

    def close(states, due, keys):
        def do(states):
            pick = lambda n, o: jnp.where(due.reshape((-1,) + (1,) * (n.ndim - 1)), n, o)
            return jax.tree_util.tree_map(pick, update(states, keys), states)

        return jax.lax.cond(jnp.any(due), do, lambda s: s, states)

    def body(states, x):
        o, a, o2, valid, end, t = x
        g = lambda v: v[run_seed]
        states = observe(states, g(o), g(a), g(o2), g(valid))
        k = jax.vmap(lambda k: jax.random.fold_in(k, t))(keys)
        states = close(states, jax.vmap(tracker.window_full)(states), k)
        if end_update:
            states = close(states, g(valid) & g(end), jax.vmap(lambda k: jax.random.fold_in(k, 1))(k))
        loss = jax.vmap(tracker.window_record)(states)["loss"].astype(jnp.float32)  # the last closed window's
        return states, (jax.vmap(tracker.active)(states).astype(jnp.int8), loss)

    L = xs[0].shape[1]
    sw = lambda v: jnp.swapaxes(v, 0, 1)
    _, (act, loss) = jax.lax.scan(body, states, (*(sw(v) for v in xs), jnp.arange(L)))
    return act.T, loss.T


def arm_config(cfg: DetectorConfig, arm: str, n_modes: int) -> DetectorConfig:
    if arm == "known":
        return cfg.replace(max_modules=n_modes, known_modes=n_modes)
    if arm == "open":
        return cfg.replace(max_modules=max(OPEN_MAX_MODULES, n_modes), known_modes=None)
    if arm == "one":
        return cfg.replace(max_modules=1, known_modes=1)
    raise ConfigError(f"arm '{arm}' is invalid: allowed one of {list(ALL_ARMS)}")


def drift_metrics(active: np.ndarray, value: np.ndarray, loss: np.ndarray) -> dict[str, Any]:
    """One run's drift metrics (valid steps): the parameter `value` at each step and the active module's last
    window loss (NaN before the first window, and ignored)."""
    ranges = {}
    for k in np.unique(active):
        v = value[active == k]
        if v.size >= 0.01 * value.size:  # a module active on fewer than 1% of the steps spans nothing
            lo, hi = np.percentile(v, [10, 90])
            ranges[int(k)] = [float(lo), float(hi)]
    finite = loss[np.isfinite(loss)]
    return dict(
        module_ranges=ranges,
        value_range=[float(value.min()), float(value.max())],
        range_per_module=float(value.max() - value.min()) / max(len(np.unique(active)), 1),
        active_loss=float(finite.mean()) if finite.size else float("nan"),
    )


def seed_metrics(active: np.ndarray, mode: np.ndarray, window: int, n_modes: int) -> dict[str, Any]:
    """One run's metrics from its active-module trace and the true modes (valid steps only)."""
    acc = float(metrics.matched_accuracy(active, mode))
    steps = metrics.switch_delays(active, mode)
    delays = steps / window
    # premature: a module first used inside a block whose mode already has one (module 0: the first block's)
    owned, premature = {int(mode[0])}, 0
    first = np.unique(active, return_index=True)[1]
    for t in sorted(first):
        if t == 0:
            continue
        m = int(mode[t])
        premature += m in owned
        owned.add(m)
    return dict(
        matched_accuracy=acc,
        median_delay_windows=float(np.median(delays)) if delays.size else 0.0,
        max_delay_windows=float(np.max(delays)) if delays.size else 0.0,
        median_delay_steps=float(np.median(steps)) if steps.size else 0.0,  # switches inside episodes: in steps
        premature_spawns=premature,
        modules=int(np.unique(active).size),
        false_switches_per_1e5=1e5 * metrics.false_switches(active, mode) / len(mode),
    )


def evaluate(
    stream: Stream, spec: StreamSpec, settings: dict[str, DetectorConfig], arms: tuple[str, ...] = ARMS
) -> dict[str, dict[str, list[dict]]]:
    """{label: {arm: [per-seed metrics]}} of every setting on every seed of `stream`."""
    out: dict[str, dict[str, list[dict]]] = {lbl: {} for lbl in settings}
    xs = tuple(jnp.asarray(v) for v in (stream.obs, stream.action, stream.next_obs, stream.valid, stream.end))
    S = len(stream.seeds)
    value = None if stream.position is None else drift_value(spec, stream.position)
    for arm in arms:
        cfgs = {lbl: arm_config(c, arm, spec.n_modes) for lbl, c in settings.items()}
        groups: dict[Any, list[str]] = {}
        for lbl, c in cfgs.items():
            groups.setdefault(_static(c), []).append(lbl)
        for static, labels in groups.items():
            n = 1 if arm == "one" else spec.n_modes  # a single module stands in for every mode
            tracker = make_tracker(spec.env, static, n)
            states = []
            for lbl in labels:
                tk = make_tracker(spec.env, cfgs[lbl], n)
                keys = jnp.stack([jax.random.PRNGKey(10_007 + s) for s in stream.seeds])
                states.append(jax.vmap(tk.init)(keys))
            states = jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *states)
            run_seed = jnp.tile(jnp.arange(S), len(labels))
            keys = jnp.stack([jax.random.PRNGKey(20_011 + s) for s in stream.seeds] * len(labels))
            end_update = bool(getattr(tracker, "closes_at_episode_end", False))  # as hac.collect's hook
            act, loss = (np.asarray(x) for x in _trace(tracker, end_update, states, run_seed, keys, xs))
            for i, lbl in enumerate(labels):
                rows = []
                for j in range(S):
                    v = stream.valid[j]
                    r = act[i * S + j][v].astype(np.int64)
                    row = dict(seed=stream.seeds[j], **seed_metrics(r, stream.mode[j][v], static.window, spec.n_modes))
                    if value is not None:
                        row.update(drift_metrics(r, value[j][v], loss[i * S + j][v]))
                    rows.append(row)
                out[lbl][arm] = rows
    return out


def drift_value(spec: StreamSpec, position: np.ndarray) -> np.ndarray:
    """The drifting parameter's value at each drift position (the first table column that varies)."""
    column = next((v for _, v in spec.mode_set.columns if len(set(v)) > 1), None)
    if column is None:  # a table whose modes are all alike: the position itself
        return np.asarray(position, np.float64)
    return np.interp(position, np.arange(len(column)), np.asarray(column, np.float64))


def record(spec: StreamSpec, label: str, cfg: DetectorConfig, per_arm: dict[str, list[dict]]) -> dict[str, Any]:
    """One JSON record: the known arm's metrics (the open arm's as `open_*`; exact modules from the open arm
    where it ran)."""
    # relative to the thesis's detector (the shipped defaults before the action test's), so every record's
    # `setting` reads the same whichever defaults computed it
    d0 = THESIS.to_dict()
    setting = {k: v for k, v in cfg.to_dict().items() if d0.get(k) != v}
    n = spec.n_modes
    rec: dict[str, Any] = dict(
        env=spec.env,
        mode_set=f"{spec.env}/{spec.modes_label}",
        policy=spec.policy,
        label=label,
        setting=setting,
        switch_every=spec.episodes_per_block(),
        blocks=spec.blocks,
        schedule=spec.order,
    )
    if spec.mode_table is not None:
        rec["mode_table"] = {k: list(v) for k, v in spec.mode_table}
    if spec.physics != "thesis":
        rec["physics"] = spec.physics
    if spec.switch_steps is not None:
        rec["switch_steps"] = spec.switch_steps  # switches inside episodes (then switch_every counts episodes only)
    if spec.drift is not None:
        rec["drift"], rec["drift_steps"] = spec.drift, spec.drift_steps
        rec["drift_parameter"] = next((k for k, v in spec.mode_set.columns if len(set(v)) > 1), "position")
    for arm, rows in per_arm.items():
        pre = {"known": "", "open": "open_", "one": "one_"}[arm]
        if spec.drift is not None:
            rec[pre + "modules"] = float(np.mean([r["modules"] for r in rows]))
            rec[pre + "range_per_module"] = float(np.mean([r["range_per_module"] for r in rows]))
            rec[pre + "active_loss"] = float(np.nanmean([r["active_loss"] for r in rows]))
        rec[pre + "seeds"] = [r["seed"] for r in rows]
        rec[pre + "matched_accuracy"] = float(np.mean([r["matched_accuracy"] for r in rows]))
        rec[pre + "min_matched_accuracy"] = float(np.min([r["matched_accuracy"] for r in rows]))
        rec[pre + "premature_spawn_seeds"] = [r["seed"] for r in rows if r["premature_spawns"]]
        rec[pre + "median_delay_windows"] = float(np.median([r["median_delay_windows"] for r in rows]))
        rec[pre + "max_delay_windows"] = float(np.max([r["max_delay_windows"] for r in rows]))
        rec[pre + "median_delay_steps"] = float(np.median([r["median_delay_steps"] for r in rows]))
        rec[pre + "false_switches_per_1e5"] = float(np.mean([r["false_switches_per_1e5"] for r in rows]))
        rec[pre + "spurious_modules"] = float(np.mean([max(0, r["modules"] - n) for r in rows]))
        rec[pre + "exact_modules_seeds"] = [r["seed"] for r in rows if r["modules"] == n]
        rec[pre + "per_seed"] = rows
    if "open" in per_arm:
        rec["exact_modules_seeds"] = rec["open_exact_modules_seeds"]
        rec.setdefault("seeds", rec["open_seeds"])
    return rec


def run(
    streams: list[StreamSpec],
    settings: dict[str, DetectorConfig] | None = None,
    seeds: tuple[int, ...] = tuple(range(100, 120)),
    arms: tuple[str, ...] = ARMS,
    cache_dir: str | None = "runs/detector_bench",
    log=print,
) -> list[dict[str, Any]]:
    """The benchmark: every setting (label -> DetectorConfig; default the shipped defaults and the thesis's)
    on every stream; one record per (stream, setting)."""
    if settings is None:
        settings = {"defaults": DetectorConfig(), "thesis": THESIS}
    for a in arms:
        if a not in ALL_ARMS:
            raise ConfigError(f"arm '{a}' is invalid: allowed one of {list(ALL_ARMS)}")
    out = []
    for spec in streams:
        t = time.time()
        stream = make_stream(spec, seeds, cache_dir)
        t_stream = time.time() - t
        t = time.time()
        res = evaluate(stream, spec, settings, arms)
        n_steps = int(stream.valid.sum())
        log(
            f"{spec.name}: {len(seeds)} seeds, {n_steps / len(seeds):.0f} steps per seed, "
            f"stream {t_stream:.0f} s, detector {time.time() - t:.0f} s"
        )
        for lbl, cfg in settings.items():
            rec = record(spec, lbl, cfg, res[lbl])
            rec["steps_per_seed"] = n_steps / len(seeds)
            out.append(rec)
    return out


def _stream_label(r: dict[str, Any]) -> str:
    steps = f"~{r['switch_steps']}st" if "switch_steps" in r else ""
    steps += f"~{r['drift']}/{r['drift_steps']}" if "drift" in r else ""
    return f"{r['mode_set']}:{r['policy']}" + (f"@{r['physics']}" if "physics" in r else "") + steps


def table(records: list[dict[str, Any]]) -> str:
    """A plain-text table, one row per record; an arm a record lacks (`--arms open` or `known` alone) shows as -."""
    head = (
        f"{'stream':<34} {'label':<16} {'acc':>6} {'min':>6} {'delay':>5} {'max':>5} {'prem':>4} "
        f"{'fs/1e5':>7} | {'open acc':>8} {'exact':>5} {'prem':>4}"
    )
    lines = [head, "-" * len(head)]
    for r in records:
        if "matched_accuracy" in r:
            n = len(r["seeds"])
            known = (
                f"{r['matched_accuracy']:6.3f} {r['min_matched_accuracy']:6.3f} {r['median_delay_windows']:5.1f} "
                f"{r['max_delay_windows']:5.1f} {len(r['premature_spawn_seeds']):>2}/{n:<2}"
                f"{r['false_switches_per_1e5']:7.1f}"
            )
        else:
            known = f"{'-':>6} {'-':>6} {'-':>5} {'-':>5} {'-':>4} {'-':>7}"
        if "open_matched_accuracy" in r:
            n = len(r["open_seeds"])
            opened = (
                f"{r['open_matched_accuracy']:8.3f} {len(r['open_exact_modules_seeds']):>2}/{n:<2} "
                f"{len(r['open_premature_spawn_seeds']):>2}/{n}"
            )
        else:
            opened = ""
        show_steps = "switch_steps" in r and "median_delay_steps" in r
        steps = f"  (median delay {r['median_delay_steps']:.0f} steps)" if show_steps else ""
        for pre, arm in (("", "known"), ("open_", "open"), ("one_", "one")):
            if "drift" in r and pre + "active_loss" in r:
                steps += (
                    f"  [{arm}: {r[pre + 'modules']:.1f} modules, {r[pre + 'range_per_module']:.2f} "
                    f"{r['drift_parameter']} each, loss {r[pre + 'active_loss']:.4f}]"
                )
        lines.append(f"{_stream_label(r):<34} {r['label']:<16} {known} | {opened}{steps}")
    return "\n".join(lines)


def parse_seeds(text: str) -> tuple[int, ...]:
    """'100-119' or '1,2,5' -> a tuple of seeds."""
    try:
        if "-" in text:
            a, b = text.split("-")
            seeds = tuple(range(int(a), int(b) + 1))
        else:
            seeds = tuple(int(s) for s in text.split(","))
    except ValueError:
        raise ConfigError(f"--seeds '{text}': expected A-B or a comma-separated list of ints") from None
    if not seeds or min(seeds) < 0:
        raise ConfigError(f"--seeds '{text}': expected non-negative seeds")
    return seeds


def parse_setting(text: str, base: DetectorConfig | None = None) -> tuple[str, DetectorConfig]:
    """'LABEL:field=value,field=value' (values as JSON; 'detector.' prefixes allowed) -> (label, config);
    'thesis' and 'defaults' alone name the built-in settings."""
    base = DetectorConfig() if base is None else base
    if text == "defaults":
        return text, base
    if text == "thesis":
        return text, THESIS
    label, _, body = text.partition(":")
    if not label or not body:
        raise ConfigError(f"--setting '{text}': expected LABEL:FIELD=VALUE[,FIELD=VALUE...], 'defaults' or 'thesis'")
    changes = {}
    for item in re.split(r",(?![^\[]*\])", body):  # commas inside [...] belong to a list value
        k, eq, v = item.partition("=")
        k = k.strip().removeprefix("detector.")
        if not eq or k not in {f.name for f in dataclasses.fields(DetectorConfig)}:
            raise ConfigError(f"--setting '{text}': '{item}' is not FIELD=VALUE with a DetectorConfig field")
        try:
            changes[k] = json.loads(v)
        except json.JSONDecodeError:
            changes[k] = v
    return label, base.replace(**changes)
