"""Hyper-parameter search: Optuna's ask/tell driving populations.

Each batch of `batch_size` asked trials trains as ONE population (`experiment.loop.run` with `population=` the
trials' params): settings x seeds in one compiled program, so a batch costs about one run on a GPU and every
batch after the first reuses the compiled program. Each setting's objective is told to its trial.

    import cohac_jax
    base = cohac_jax.presets.get("quick").runs[0][1]                       # the cohac config
    study = cohac_jax.search(base, {"detector.phi": (0.05, 0.5), "detector.alpha": (0.005, 0.1, "log")},
                             objective="matched_accuracy", n_trials=32, batch_size=8,
                             storage="sqlite:///tune.db", study_name="phi-alpha")
    study.best_trial.params

Workers and resuming. With an RDB `storage` (`sqlite:///file.db` on one machine, `postgresql://...` across
machines) the study is loaded if it exists, and `n_trials` is the size of the study: a worker asks trials
until the study holds `n_trials` finished ones (COMPLETE or FAIL), so the same command after a kill finishes
the remainder, and several workers started with the same storage and study name share the work. Trials are
numbered by the storage in creation order; a worker keeps only trials numbered below `n_trials` (one it got
past that, because another worker took the last slots at the same moment, goes back to the queue as WAITING),
so a study never holds more than `n_trials` finished trials.

A worker records its identity (host, process) and a heartbeat on each trial it runs. A RUNNING trial whose
worker is gone (same host: its process is dead; any host: no heartbeat for `stale_after_s`) goes back to
WAITING with its params, so the next worker reruns that very trial (same number, same params) rather than
losing it; after `max_requeues` such interruptions it is marked FAIL instead. A worker with nothing left to
ask waits for the other workers' running trials, and picks up any that go back to the queue.

The stages: `tune.space` (the space and the objectives), `tune.workers` (worker liveness, requeueing),
this module (the study, a batch as one population, the loop, the CLI's report).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optuna
from optuna.distributions import BaseDistribution, CategoricalDistribution, IntDistribution
from optuna.trial import TrialState

from cohac_jax.api import Results
from cohac_jax.config import ConfigError
from cohac_jax.experiment import loop
from cohac_jax.experiment.config import ExperimentConfig
from cohac_jax.tune.space import Objective, objective_fn, parse_space
from cohac_jax.tune.workers import HEARTBEAT, WORKER, Heartbeat, give_back, requeue_stale, this_worker

__all__ = ["open_study", "parse_space_args", "report", "search"]

# user attrs of the study: what its trials measured, so a worker with other settings cannot join it
_STUDY_KEYS = ("cohac:objective", "cohac:config")


# ----------------------------------------------------------------------------------------------
# The study
# ----------------------------------------------------------------------------------------------
def open_study(
    storage: str | optuna.storages.BaseStorage | None,
    study_name: str | None,
    direction: str,
    sampler_seed: int | None = None,
) -> optuna.Study:
    """Create or load (`load_if_exists`) the study. A `sqlite:///` URL gets a long busy timeout, since
    several workers write to the file."""
    if isinstance(storage, str):
        kwargs = {"connect_args": {"timeout": 120}} if storage.startswith("sqlite") else {}
        path = storage[len("sqlite:///") :] if storage.startswith("sqlite:///") else ""
        if path and path != ":memory:":
            os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        for attempt in range(4):
            try:
                storage = optuna.storages.RDBStorage(storage, engine_kwargs=kwargs)
                break
            except Exception as e:  # a bad URL, a missing driver, an unreachable server: before anything compiles
                # workers started together on a fresh database race to create its tables (table exists,
                # alembic version row taken): the loser retries and finds them made
                from sqlalchemy.exc import DBAPIError

                if attempt == 3 or not isinstance(e, DBAPIError):
                    raise ConfigError(f"storage {storage!r} cannot be opened: {type(e).__name__}: {e}") from None
                time.sleep(1.0 + attempt)
    study = optuna.create_study(
        storage=storage,
        study_name=study_name,
        direction=direction,
        sampler=_sampler(sampler_seed, 0),
        load_if_exists=True,
    )
    if study.direction.name.lower() != direction:
        raise ConfigError(
            f"study {study.study_name!r} exists with direction {study.direction.name.lower()}, not {direction}"
        )
    return study


def _sampler(seed: int | None, number: int) -> optuna.samplers.BaseSampler:
    # constant_liar: trials still running (this batch's, other workers') count as bad, so one batch spreads
    # out instead of asking the same point batch_size times. A given seed is mixed with the trial number:
    # workers sharing one seed must not draw the same start-up points.
    s = None if seed is None else (seed * 1_000_003 + number) % 2**32
    return optuna.samplers.TPESampler(seed=s, constant_liar=True)


def _claim_study(study: optuna.Study, objective: str, base: ExperimentConfig) -> None:
    """Record (or check) what the study measures: every worker of a study must train the same experiment."""
    from cohac_jax.checkpoint import fingerprint

    mine = {"cohac:objective": objective, "cohac:config": fingerprint(base.to_dict())}
    have = study.user_attrs
    for key in _STUDY_KEYS:
        if key in have and have[key] != mine[key]:
            what = "objective" if key == "cohac:objective" else "base config (preset, --set, seeds)"
            raise ConfigError(
                f"study {study.study_name!r} was created with another {what} ({have[key]!r}, here {mine[key]!r}); "
                "use another --study-name"
            )
    for key in _STUDY_KEYS:
        if key not in have:
            study.set_user_attr(key, mine[key])


def _finished(study: optuna.Study) -> tuple[int, int]:
    trials = study.get_trials(deepcopy=False)
    return sum(t.state.is_finished() for t in trials), sum(t.state == TrialState.RUNNING for t in trials)


# ----------------------------------------------------------------------------------------------
# A batch: one population
# ----------------------------------------------------------------------------------------------
def _bad_runs(state: Any, runs: int) -> list[str | None]:
    """Per run: the first floating leaf of the final state holding NaN or inf (None: all finite). Reduced on
    the device, so only `runs` booleans per leaf come back."""
    out: list[str | None] = [None] * runs
    for path, x in jax.tree_util.tree_leaves_with_path(state):
        if not (hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating)) or x.ndim == 0 or x.shape[0] != runs:
            continue
        ok = np.asarray(jnp.isfinite(x).reshape(runs, -1).all(axis=1))
        for r in np.flatnonzero(~ok):
            out[r] = out[r] or "state" + jax.tree_util.keystr(path)
    return out


def _nonfinite_tables(r: Results) -> str | None:
    for table in ("train", "windows", "tests"):
        df = getattr(r, table)
        if not len(df):
            continue
        num = df.select_dtypes("floating")
        bad = [c for c in num if not np.isfinite(num[c].to_numpy()).all()]
        if bad:
            return f"{table}.{bad[0]}"
    return None


def _write_batch(out: str, numbers: list[int], cfg: ExperimentConfig, r: dict) -> str:
    """The batch's tables as a results directory (`cohac_jax.load` reads it), named after its trials."""
    from cohac_jax.results import atomic_write_json, atomic_write_text

    name = "trials-" + "-".join(str(n) for n in numbers)
    d, k = os.path.join(out, name), 1
    while os.path.exists(d):  # a requeued trial's second attempt keeps the first one's tables
        k += 1
        d = os.path.join(out, f"{name}.attempt{k}")
    os.makedirs(d)
    atomic_write_json(os.path.join(d, "config.json"), cfg.to_dict())
    for t in ("tests", "train", "windows"):
        atomic_write_text(os.path.join(d, f"{t}.csv"), r[t].to_csv(index=False))
    atomic_write_json(os.path.join(d, "summary.json"), r["summary"])
    return d


def _run_batch(
    study: optuna.Study,
    trials: list[optuna.Trial],
    base: ExperimentConfig,
    space: dict[str, BaseDistribution],
    objective: tuple[str, Callable],
    batch_size: int,
    heartbeat_s: float,
    progress: bool,
    out: str | None,
    log: Callable[[str], None] = print,
) -> None:
    t0 = time.time()
    params = [{k: _native(space[k], t.params[k]) for k in space} for t in trials]
    # pad a short last batch with copies: every batch then has one shape and reuses one compiled program
    population = tuple(params + [params[-1]] * (batch_size - len(params)))
    cfg = base.replace(population=population)
    numbers = [t.number for t in trials]
    hb = Heartbeat(study._storage, [t._trial_id for t in trials], heartbeat_s)
    hb.beat()
    try:
        with hb:
            # the batch's training bar (plain lines now and then in a log)
            r = loop.run(cfg, progress=progress, check_divergence=False)
            # NaN anywhere in a run's final state (e.g. the detector's lambda) fails its setting too
            bad_state = _bad_runs(r["state"], cfg.runs)
            del r["state"]  # the next batch allocates its own: don't hold two
    except Exception as e:  # a batch that raises fails its trials; the search goes on
        reason = f"{type(e).__name__}: {e}"[:500]
        for t in trials:
            _tell(study, t, None, {"fail_reason": reason, "seeds": list(base.seeds)})
        log(f"trials {numbers}: FAIL ({reason}) [{time.time() - t0:.1f} s]")
        return
    except BaseException:  # interrupted (Ctrl-C, SystemExit): the trials go back to the queue at once
        for t in trials:
            try:
                give_back(study._storage, t._trial_id)
            except Exception:
                pass
        raise
    wall = time.time() - t0
    res = Results(cfg, r["tests"], r["train"], r["windows"], r["summary"])
    where = _write_batch(out, numbers, cfg, r) if out else None
    name, fn = objective
    n_seeds, shown = len(base.seeds), []
    for k, t in enumerate(trials):
        attrs: dict[str, Any] = {"seeds": list(base.seeds), "batch": numbers, "batch_wall_s": round(wall, 2)}
        if where:
            attrs["results_dir"] = where
        part = res.setting(k)
        reason = _nonfinite_tables(part) or next((b for b in bad_state[k * n_seeds : (k + 1) * n_seeds] if b), None)
        value = math.nan
        if reason is None:
            try:
                value, per_seed = fn(part)
                attrs["per_seed"] = per_seed
            except Exception as e:  # a user objective that raises fails its trial only
                reason = f"objective raised {type(e).__name__}: {e}"[:500]
        if reason is None and not math.isfinite(value):
            reason = f"objective {name} is {value}"
        if reason is not None:
            attrs["fail_reason"] = f"non-finite {reason}" if not reason.startswith("objective") else reason
        _tell(study, t, None if reason else value, attrs)
        shown.append("FAIL" if reason else f"{value:.3f}")
    log(f"trials {numbers}: {', '.join(shown)} [{wall:.1f} s]")


def _best(study: optuna.Study) -> str | None:
    """'best 0.850 (trial 3)', None before a trial completed."""
    try:
        t = study.best_trial
    except ValueError:
        return None
    return f"best {t.value:.3f} (trial {t.number})"


def _native(dist: BaseDistribution, v: Any) -> int | float:
    """A param as the config field wants it (an int field gets an int)."""
    if isinstance(dist, IntDistribution) or (isinstance(dist, CategoricalDistribution) and isinstance(v, int)):
        return int(v)
    return float(v)


def _tell(study: optuna.Study, trial: optuna.Trial, value: float | None, attrs: dict[str, Any]) -> None:
    try:
        for k, v in attrs.items():
            trial.set_user_attr(k, v)
        if value is None:
            study.tell(trial, state=TrialState.FAIL, skip_if_finished=True)
        else:
            study.tell(trial, value, skip_if_finished=True)
    except optuna.exceptions.UpdateFinishedTrialError:
        pass  # another worker took it for stale and finished it: its result stands


def _ask(
    study: optuna.Study, k: int, n_trials: int, space: dict[str, BaseDistribution], sampler_seed: int | None
) -> list[optuna.Trial]:
    """Up to k trials numbered below n_trials, each with its params suggested and this worker stamped on it."""
    me, trials = this_worker(), []
    for _ in range(k):
        t = study.ask()
        if t.number >= n_trials:  # another worker took the last slots since we counted
            give_back(study._storage, t._trial_id)
            break
        study._storage.set_trial_system_attr(t._trial_id, WORKER, me)
        study._storage.set_trial_system_attr(t._trial_id, HEARTBEAT, time.time())
        if sampler_seed is not None:
            study.sampler = _sampler(sampler_seed, t.number)
        for name, dist in space.items():  # a requeued trial keeps the params it had (optuna returns them)
            if isinstance(dist, CategoricalDistribution):
                t.suggest_categorical(name, dist.choices)
            elif isinstance(dist, IntDistribution):
                t.suggest_int(name, dist.low, dist.high, step=dist.step, log=dist.log)
            else:
                t.suggest_float(name, dist.low, dist.high, step=dist.step, log=dist.log)
        trials.append(t)
    return trials


def search(
    base: ExperimentConfig,
    space: Mapping[str, Any],
    objective: Objective = "final_success",
    n_trials: int = 20,
    batch_size: int = 8,
    seeds: tuple[int, ...] | list[int] = (0, 1),
    storage: str | optuna.storages.BaseStorage | None = None,
    study_name: str | None = None,
    direction: str = "maximize",
    sampler_seed: int | None = None,
    progress: bool = False,
    out: str | None = None,
    *,
    heartbeat_s: float = 30.0,
    stale_after_s: float = 300.0,
    max_requeues: int = 2,
) -> optuna.Study:
    """Search `space` around `base` with Optuna (TPE), `batch_size` trials at a time as one population.

    base: the experiment (agent, env, protocol, every field not searched); its seeds and population are
        replaced by `seeds` and each batch's trials.
    space: {POPULATION_FIELDS name: FloatDistribution | CategoricalDistribution | (lo, hi) | (lo, hi, "log")},
        e.g. {"detector.phi": (0.05, 0.5), "hac.actor_lr": (1e-4, 1e-2, "log")}.
    objective: "final_success" (final test phase's mean success), "auc" (mean over test phases of the mean
        test success), "matched_accuracy" (detector matched mode accuracy, detector agents only), or a callable
        taking one setting's `Results` (state None) and returning a float.
    n_trials: the size of the study: ask until it holds this many finished (COMPLETE or FAIL) trials,
        counting trials of earlier runs and other workers of the same stored study.
    batch_size: trials per population (a short last batch is padded with copies, so all batches share one
        compiled program).
    storage: None (in memory, not resumable), an Optuna RDB URL such as "sqlite:///search.db" or
        "postgresql://user:pw@host/db", or an optuna storage object. With a URL, give a `study_name`.
    direction: "maximize" or "minimize". sampler_seed: reproducible sampling (mixed with each trial number).
    progress: trials finished of `n_trials` with the best value so far (a bar on a terminal, around each batch's
        training bar; elsewhere a line per batch and the training's plain lines); False: quiet.
    out: a folder for each batch's tables (one results directory per batch, readable by `cohac_jax.load`).
    heartbeat_s / stale_after_s / max_requeues: how often a worker stamps its running trials, after how long
        without a stamp a trial counts as abandoned (then it is rerun), and how often before it fails instead.

    A setting whose runs hold NaN or inf anywhere (train/window/test tables, final state) or whose objective
    is not finite is told FAIL with `fail_reason`; a batch that raises fails its trials; the search goes on.
    Each trial's user attrs: seeds, per_seed (built-in objectives), batch (trial numbers trained together),
    batch_wall_s, results_dir (with `out`), fail_reason. Every argument is checked (ConfigError) before
    anything compiles. Returns the study (`study.best_trial`, `study.trials_dataframe()`).
    """
    if not isinstance(base, ExperimentConfig):
        raise ConfigError(f"base = {type(base).__name__} is invalid: allowed an ExperimentConfig")
    for nm, v in (("n_trials", n_trials), ("batch_size", batch_size), ("max_requeues", max_requeues)):
        if not isinstance(v, int) or isinstance(v, bool) or v < (0 if nm == "max_requeues" else 1):
            raise ConfigError(f"{nm} = {v!r} is invalid: allowed a positive int")
    if direction not in ("maximize", "minimize"):
        raise ConfigError(f"direction = {direction!r} is invalid: allowed 'maximize' or 'minimize'")
    if not (heartbeat_s > 0 and stale_after_s > heartbeat_s):
        raise ConfigError(f"heartbeat_s = {heartbeat_s}, stale_after_s = {stale_after_s}: need 0 < heartbeat < stale")
    base = base.replace(seeds=tuple(seeds), population=())
    parsed = parse_space(base, space)
    obj = objective_fn(base, objective)
    if isinstance(storage, str) and study_name is None:
        raise ConfigError("a stored study needs a study_name (workers and reruns find it by name)")
    study = open_study(storage, study_name, direction, sampler_seed)
    _claim_study(study, obj[0], base)
    from cohac_jax.progress import Progress, on_terminal

    # a bar of trials around each batch's training bar on a terminal; in a log, a line per batch
    shown = progress and on_terminal()
    bar = Progress(n_trials, f"search {study.study_name}", unit="trial", enabled=shown, initial=_finished(study)[0])
    log = bar.echo if shown else (lambda msg: print(msg, flush=True)) if progress else (lambda msg: None)
    try:
        _search_loop(study, base, parsed, obj, n_trials, batch_size, sampler_seed, stale_after_s, max_requeues,
                     heartbeat_s, progress, out, bar, log)  # fmt: skip
    finally:
        bar.close()
    return study


def _search_loop(
    study, base, parsed, obj, n_trials, batch_size, sampler_seed, stale_after_s, max_requeues, heartbeat_s,
    progress, out, bar, log,
) -> None:  # fmt: skip
    """Ask, train a batch, tell, until the study holds `n_trials` finished trials (see `search`)."""
    poll = min(5.0, heartbeat_s)
    while True:
        requeue_stale(study, stale_after_s, max_requeues)
        done, running = _finished(study)
        room = n_trials - done - running
        if room <= 0:
            if running == 0:
                break
            time.sleep(poll)  # the others' trials finish or come back to the queue
            continue
        trials = _ask(study, min(batch_size, room), n_trials, parsed, sampler_seed)
        if not trials:
            time.sleep(poll)
            continue
        # every batch padded to one size: one compiled program for the whole search (and its reruns)
        _run_batch(study, trials, base, parsed, obj, min(batch_size, n_trials), heartbeat_s, progress, out, log)
        done = _finished(study)[0]
        best = _best(study)
        bar.update(done, [best] if best else [])
        if progress and bar.mode != "bar":
            log(f"search: {done}/{n_trials} trials finished" + (f" | {best}" if best else ""))
        if out:
            from cohac_jax.results import atomic_write_text

            atomic_write_text(os.path.join(out, "trials.csv"), study.trials_dataframe().to_csv(index=False))


# ----------------------------------------------------------------------------------------------
# Command-line helpers (`cohac search`)
# ----------------------------------------------------------------------------------------------
def parse_space_args(specs: list[str]) -> dict[str, tuple]:
    """['detector.phi=0.05:0.5', 'detector.alpha=0.005:0.1:log'] -> {'detector.phi': (0.05, 0.5), ...}."""
    space: dict[str, tuple] = {}
    for text in specs:
        name, _, rng = text.partition("=")
        parts = rng.split(":")
        try:
            if not name.strip() or len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] != "log"):
                raise ValueError
            space[name.strip()] = (float(parts[0]), float(parts[1]), *parts[2:])
        except ValueError:
            raise ConfigError(f"--space {text!r}: expected SECTION.FIELD=LO:HI or SECTION.FIELD=LO:HI:log") from None
    return space


def report(study: optuna.Study, names: list[str], top: int = 10) -> tuple[str, bool]:
    """The best trial and a table of the `top` best (and failed) trials; False when none completed."""
    trials = study.get_trials(deepcopy=False)
    done = [t for t in trials if t.state == TrialState.COMPLETE]
    failed = [t for t in trials if t.state == TrialState.FAIL]
    lines = [f"\nstudy {study.study_name}: {len(done)} complete, {len(failed)} failed, {len(trials)} in all"]
    if not done:
        return "\n".join([*lines, "no trial completed (see each trial's fail_reason)"]), False
    best = study.best_trial
    lines.append(f"best trial {best.number}: value {best.value:.4f}")
    lines += [f"  {k} = {best.params.get(k, math.nan):.6g}" for k in names]
    rows = sorted(done, key=lambda t: t.value, reverse=study.direction.name == "MAXIMIZE")[:top]
    lines.append("\n  trial     value  " + "  ".join(f"{k:>18}" for k in names))
    for t in rows:
        lines.append(
            f"  {t.number:>5}  {t.value:8.4f}  " + "  ".join(f"{t.params.get(k, math.nan):>18.6g}" for k in names)
        )
    lines += [f"  {t.number:>5}      FAIL  {t.user_attrs.get('fail_reason', '')}" for t in failed[:top]]
    return "\n".join(lines), True
