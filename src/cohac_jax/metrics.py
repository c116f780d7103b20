"""Host-side metrics for detector quality and for summarising runs over seeds (SPEC sections 5-6).

Everything here is plain numpy/scipy and runs on arrays that came back from a compiled program;
nothing is traced or jitted.

Conventions shared by the trace functions
-----------------------------------------
* A *trace* is a 1-D integer array over steps (detector windows, episodes, primitive steps: the
  functions do not care which). `pred` holds module ids (the detector's active module), `true`
  holds mode ids.
* Negative entries mean "nothing here": a negative `pred` is "no module active" (always wrong
  once mapped), a negative `true` is padding and the step is skipped by `confusion` and
  `matched_accuracy`. The event functions (`switch_delays`, `false_switches`) need a fully valid
  `true` trace and raise otherwise, because a change into or out of padding is not a mode change.
* A *mapping* is an int array `mapping[module] -> mode` with -1 for modules matched to no mode;
  `match_modules` builds it. Applying it to `pred` gives the *mapped prediction*.

Summary statistics over seeds
-----------------------------
`t_interval` (mean and Student-t half-width) and `iqm` / `iqm_bootstrap` (interquartile mean with
a percentile bootstrap over runs) reduce one axis (the seeds) and broadcast over the others. NaNs
are ignored slice by slice; slices with fewer than two finite values get a NaN interval width
(one run says nothing about spread, and 0 would claim certainty).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping

import numpy as np
from numpy.typing import ArrayLike, NDArray

# scipy.special, not scipy.stats or scipy.optimize at import: those two are about 40% of `import cohac_jax` (every
# process of a grid, sweep or search pays it); the t quantile is scipy.stats.t.ppf's own kernel (stdtrit)
from scipy import special

__all__ = [
    "apply_mapping",
    "confusion",
    "false_switches",
    "iqm",
    "iqm_bootstrap",
    "live_modules",
    "match_modules",
    "matched_accuracy",
    "success_by_mode",
    "success_rate",
    "switch_delays",
    "t_interval",
]


# ----------------------------------------------------------------------------------------------
# helpers


def _trace(x: ArrayLike, name: str) -> NDArray[np.int64]:
    """A 1-D int64 copy of a trace; rejects other ranks and non-integer values."""
    a = np.asarray(x)
    if a.ndim != 1:
        raise ValueError(f"{name} must be a 1-D trace, got shape {a.shape}")
    if a.size and not np.issubdtype(a.dtype, np.integer):
        if not np.all(np.isfinite(a)) or not np.all(a == np.round(a)):
            raise ValueError(f"{name} must hold integer ids")
    return a.astype(np.int64)


def _pair(pred: ArrayLike, true: ArrayLike) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    p, t = _trace(pred, "pred"), _trace(true, "true")
    if p.shape != t.shape:
        raise ValueError(f"pred and true differ in length: {p.shape} vs {t.shape}")
    return p, t


def _n_ids(x: NDArray[np.int64]) -> int:
    """Number of ids implied by a trace: max non-negative id + 1 (0 for an empty/all-negative trace)."""
    valid = x[x >= 0]
    return int(valid.max()) + 1 if valid.size else 0


def _as_mapping(mapping: ArrayLike | Mapping[int, int]) -> NDArray[np.int64]:
    """Accept an array `mapping[module] -> mode` or a dict {module: mode}; return the array form."""
    if isinstance(mapping, Mapping):
        n = max(mapping, default=-1) + 1
        out = np.full(n, -1, dtype=np.int64)
        for k, v in mapping.items():
            out[int(k)] = int(v)
        return out
    out = np.asarray(mapping, dtype=np.int64)
    if out.ndim != 1:
        raise ValueError(f"mapping must be 1-D, got shape {out.shape}")
    return out


def _scalar(a: NDArray[np.float64]) -> float | NDArray[np.float64]:
    """0-d results as Python floats, others as arrays."""
    a = np.asarray(a, dtype=np.float64)
    return float(a) if a.ndim == 0 else a


def _require_valid_true(t: NDArray[np.int64]) -> None:
    if np.any(t < 0):
        raise ValueError("true must not contain negative (padding) entries for event metrics; slice them off first")


# ----------------------------------------------------------------------------------------------
# module <-> mode matching


def confusion(pred: ArrayLike, true: ArrayLike, n_pred: int | None = None, n_true: int | None = None) -> NDArray:
    """Co-occurrence counts `C[i, j]` = number of steps with `pred == i` and `true == j`.

    Args:
      pred: 1-D trace of module ids.
      true: 1-D trace of mode ids, same length.
      n_pred, n_true: matrix size; default max id + 1 of the respective trace. Ids beyond a given
        size raise.

    Returns:
      int64 array of shape (n_pred, n_true). Steps where either entry is negative are dropped.
    """
    p, t = _pair(pred, true)
    n_pred = _n_ids(p) if n_pred is None else int(n_pred)
    n_true = _n_ids(t) if n_true is None else int(n_true)
    keep = (p >= 0) & (t >= 0)
    p, t = p[keep], t[keep]
    if p.size and (p.max() >= n_pred or t.max() >= n_true):
        raise ValueError(f"ids exceed the matrix size ({n_pred}, {n_true})")
    c = np.zeros((n_pred, n_true), dtype=np.int64)
    np.add.at(c, (p, t), 1)
    return c


def match_modules(
    pred: ArrayLike, true: ArrayLike, n_pred: int | None = None, n_true: int | None = None
) -> NDArray[np.int64]:
    """One-to-one module -> mode assignment maximising the number of agreeing steps (Hungarian).

    Uses `scipy.optimize.linear_sum_assignment` on the confusion matrix, so it works for
    `n_pred != n_true`: with more modules than modes the surplus modules stay unmatched, with
    fewer modules some modes get no module.

    Returns:
      int64 array of length `n_pred` with `mapping[module] = mode`, or -1 for a module that is
      unmatched. A pair the solver forms with zero co-occurrence is also reported as -1: such a
      pairing is an arbitrary tie-break, contributes nothing to accuracy, and would otherwise make
      a never-right module look "mapped" to a mode it never saw.
    """
    c = confusion(pred, true, n_pred, n_true)
    mapping = np.full(c.shape[0], -1, dtype=np.int64)
    if c.size == 0:
        return mapping
    from scipy.optimize import linear_sum_assignment

    rows, cols = linear_sum_assignment(c, maximize=True)
    hit = c[rows, cols] > 0
    mapping[rows[hit]] = cols[hit]
    return mapping


def apply_mapping(pred: ArrayLike, mapping: ArrayLike | Mapping[int, int]) -> NDArray[np.int64]:
    """The mapped prediction: `mapping[pred]`, with -1 wherever `pred` is negative.

    A module id beyond the mapping raises (it would mean the mapping was built on other data).
    """
    p = _trace(pred, "pred")
    m = _as_mapping(mapping)
    if p.size and p.max() >= m.size:
        raise ValueError(f"pred holds module {p.max()} but the mapping covers only {m.size} modules")
    return np.where(p >= 0, m[np.clip(p, 0, None)] if m.size else -1, -1).astype(np.int64)


def matched_accuracy(
    pred: ArrayLike,
    true: ArrayLike,
    window: int | None = None,
    per_window_matching: bool = False,
    mapping: ArrayLike | Mapping[int, int] | None = None,
    n_pred: int | None = None,
    n_true: int | None = None,
) -> float | NDArray[np.float64]:
    """Fraction of steps whose mapped prediction equals the true mode.

    Args:
      pred, true: 1-D traces of module ids and mode ids.
      window: None -> one number for the whole trace. An int k -> one number per consecutive block
        of k steps (the last block may be shorter; it is kept).
      per_window_matching: with `window`, False (default) uses one global matching for the whole
        trace, so a detector that relabels modes between windows is penalised: this is "does
        module i mean mode j throughout". True re-matches inside every window, which only asks
        whether the window's steps are partitioned correctly; it is optimistic (a constant
        prediction scores the majority-mode share) and ignores label consistency over time.
      mapping: a fixed module -> mode mapping to use instead of matching (e.g. one computed on a
        different part of the run). Cannot be combined with `per_window_matching=True`.
      n_pred, n_true: passed to `match_modules` (matters only for the unmatched-module bookkeeping).

    Returns:
      a float, or a float array of shape (ceil(T / window),). Steps with negative `true` are
      skipped; negative `pred` counts as wrong. A window (or trace) with no valid step gives NaN.
    """
    p, t = _pair(pred, true)
    if mapping is not None and per_window_matching:
        raise ValueError("a fixed mapping and per_window_matching=True are mutually exclusive")
    if window is not None and window <= 0:
        raise ValueError("window must be positive")
    # sizes from the whole trace, so every per-window mapping covers every module id
    n_pred = _n_ids(p) if n_pred is None else int(n_pred)
    n_true = _n_ids(t) if n_true is None else int(n_true)

    def acc(ps: NDArray[np.int64], ts: NDArray[np.int64]) -> float:
        valid = ts >= 0
        if not valid.any():
            return float("nan")
        if per_window_matching:
            m = match_modules(ps, ts, n_pred, n_true)
        else:
            m = global_map
        return float(np.sum((apply_mapping(ps, m) == ts) & valid)) / int(valid.sum())

    global_map = None
    if not per_window_matching:
        global_map = match_modules(p, t, n_pred, n_true) if mapping is None else _as_mapping(mapping)
    if window is None:
        return acc(p, t)
    return np.array([acc(p[s : s + window], t[s : s + window]) for s in range(0, p.size, window)], dtype=np.float64)


# ----------------------------------------------------------------------------------------------
# switching events


def switch_delays(
    pred: ArrayLike, true: ArrayLike, mapping: ArrayLike | Mapping[int, int] | None = None
) -> NDArray[np.float64]:
    """Steps from each true mode change until the mapped prediction first shows the new mode.

    A true change happens at step t >= 1 when `true[t] != true[t-1]`; call the new mode m. Its
    delay is the smallest d >= 0 with `mapped[t + d] == m`, searched only inside the segment that
    starts at t (up to the next true change or the end of the trace). If the prediction never
    reaches m inside the segment the delay is `np.inf` (censored: `np.isfinite` gives the detected
    fraction, and the finite entries the delays). A prediction that already showed m at t (e.g.
    it switched early) gives 0. The initial segment (step 0) is not a change and has no entry.

    Args:
      pred, true: 1-D traces; `true` must not contain padding.
      mapping: module -> mode; default `match_modules(pred, true)` over the whole trace.

    Returns:
      float64 array with one entry per true change, in time order.
    """
    p, t = _pair(pred, true)
    _require_valid_true(t)
    m = match_modules(p, t) if mapping is None else _as_mapping(mapping)
    mapped = apply_mapping(p, m)
    changes = np.flatnonzero(t[1:] != t[:-1]) + 1
    ends = np.append(changes, t.size)[1:]  # each segment runs to the next change (or the end)
    out = np.empty(changes.size, dtype=np.float64)
    for k, (s, e) in enumerate(zip(changes, ends, strict=True)):
        right = mapped[s:e] == t[s]
        out[k] = float(np.argmax(right)) if right.any() else np.inf
    return out


def false_switches(pred: ArrayLike, true: ArrayLike, mapping: ArrayLike | Mapping[int, int] | None = None) -> int:
    """Number of prediction switches that land on a wrong mode.

    A *switch* is a step t >= 1 with `pred[t] != pred[t-1]` (raw module ids, so switching between
    two modules is a switch even if neither is matched). It is *false* when, right after it, the
    mapped prediction differs from the true mode: `mapped[t] != true[t]`. So a one-step blip away
    from a correct module and back counts as 1 false switch (the switch back is correct), a switch
    between two wrong modules counts 1, and a late-but-correct switch after a mode change counts 0.

    Args:
      pred, true: 1-D traces; `true` must not contain padding.
      mapping: module -> mode; default `match_modules(pred, true)` over the whole trace.
    """
    p, t = _pair(pred, true)
    _require_valid_true(t)
    m = match_modules(p, t) if mapping is None else _as_mapping(mapping)
    mapped = apply_mapping(p, m)
    switched = np.flatnonzero(p[1:] != p[:-1]) + 1
    return int(np.sum(mapped[switched] != t[switched]))


def live_modules(trace: ArrayLike, axis: int | None = None) -> int | NDArray[np.int64]:
    """Number of distinct non-negative module ids used in a trace.

    Args:
      trace: int array of module ids (negative = no module, not counted).
      axis: None counts over the whole array; an int counts along that axis and returns an array
        over the remaining axes (e.g. `(runs, steps)` with `axis=-1` -> one count per run).
    """
    a = np.asarray(trace)
    if axis is None:
        return int(np.unique(a[a >= 0]).size)
    s = np.sort(np.moveaxis(a, axis, -1), axis=-1)
    # count positions where a new non-negative value starts in the sorted slice
    new = np.concatenate([np.ones(s.shape[:-1] + (1,), dtype=bool), s[..., 1:] != s[..., :-1]], axis=-1)
    return np.sum(new & (s >= 0), axis=-1).astype(np.int64)


# ----------------------------------------------------------------------------------------------
# per-phase rates


def success_rate(success: ArrayLike, axis: int | None = -1) -> float | NDArray[np.float64]:
    """Mean of a success indicator along `axis` (default: episodes, the last axis), ignoring NaNs.

    NaN entries (e.g. episodes masked out) are skipped; an all-NaN slice gives NaN.
    """
    a = np.asarray(success, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = np.sum(np.isfinite(a), axis=axis)
        out = np.nansum(a, axis=axis) / np.where(n > 0, n, np.nan)
    return _scalar(out)


def success_by_mode(success: ArrayLike, mode: ArrayLike, n_modes: int) -> NDArray[np.float64]:
    """Success rate per true mode over the last (episode) axis.

    Args:
      success: (..., episodes) success indicators.
      mode: (..., episodes) true mode of each episode, same shape (broadcastable).
      n_modes: number of modes.

    Returns:
      (..., n_modes) rates; NaN for a mode with no (finite) episode in that slice. NaN successes
      are masked out, as in `success_rate`.
    """
    s = np.asarray(success, dtype=np.float64)
    m = np.asarray(mode)
    s, m = np.broadcast_arrays(s, m)
    onehot = (m[..., None] == np.arange(n_modes)) & np.isfinite(s)[..., None]  # (..., E, M); NaN = masked
    num = np.sum(np.where(onehot, s[..., None], 0.0), axis=-2)
    den = np.sum(onehot, axis=-2)
    with np.errstate(invalid="ignore", divide="ignore"):
        return num / np.where(den > 0, den, np.nan)


# ----------------------------------------------------------------------------------------------
# summaries over seeds


def t_interval(
    x: ArrayLike, axis: int = 0, confidence: float = 0.95
) -> tuple[float | NDArray[np.float64], float | NDArray[np.float64]]:
    """Mean and half-width of the Student-t confidence interval of the mean along `axis` (seeds).

    The interval is `mean +- t_{(1+c)/2, n-1} * s / sqrt(n)` with the sample standard deviation
    `s` (ddof=1), as `scipy.stats.t.interval(c, n-1, loc=mean, scale=sem)`.

    NaNs are ignored per slice (n counts the finite values). With n == 1 the half-width is NaN
    (no spread can be estimated; 0 would claim certainty); with n == 0 both are NaN. Identical
    values give half-width 0.

    Returns:
      (mean, half_width), floats for 1-D input, else arrays over the remaining axes.
    """
    a = np.moveaxis(np.asarray(x, dtype=np.float64), axis, 0)
    finite = np.isfinite(a)
    n = finite.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.nansum(np.where(finite, a, 0.0), axis=0) / np.where(n > 0, n, np.nan)
        dev2 = np.where(finite, (a - mean) ** 2, 0.0).sum(axis=0)
        sd = np.sqrt(dev2 / np.where(n > 1, n - 1, np.nan))
        tq = special.stdtrit(np.where(n > 1, n - 1, np.nan), 0.5 + confidence / 2.0)  # = stats.t.ppf, bit for bit
        half = tq * sd / np.sqrt(n)
    return _scalar(mean), _scalar(half)


def _iqm_sorted(s: NDArray[np.float64], n: NDArray[np.int64]) -> NDArray[np.float64]:
    """IQM along axis 0 of an array sorted along axis 0 with NaNs last; `n` = finite count per slice.

    Trims `floor(0.25 * n)` values from each end, exactly like `scipy.stats.trim_mean(x, 0.25)`,
    but with a per-slice n so NaNs can be dropped.
    """
    cut = (n // 4)[None]  # int(0.25 * n) for n >= 0
    i = np.arange(s.shape[0]).reshape((-1,) + (1,) * (s.ndim - 1))
    keep = (i >= cut) & (i < n[None] - cut)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(keep, s, 0.0).sum(axis=0) / np.where(n > 0, keep.sum(axis=0), np.nan)


def iqm(x: ArrayLike, axis: int = 0) -> float | NDArray[np.float64]:
    """Interquartile mean along `axis`: the mean after trimming 25% of the values from each end.

    Same semantics as `scipy.stats.trim_mean(x, 0.25, axis)`: `floor(n / 4)` values are cut from
    each end, so for n = 8 it is the mean of the middle 4, for n = 5 of the middle 3, and for
    n < 4 nothing is trimmed (plain mean). NaNs are dropped per slice first (n counts finite
    values); an all-NaN slice gives NaN.
    """
    a = np.moveaxis(np.asarray(x, dtype=np.float64), axis, 0)
    a = np.where(np.isfinite(a), a, np.nan)  # +-inf are treated as missing, like NaN
    return _scalar(_iqm_sorted(np.sort(a, axis=0), np.isfinite(a).sum(axis=0)))


def iqm_bootstrap(
    x: ArrayLike, n_boot: int = 2000, confidence: float = 0.95, seed: int = 0, axis: int = 0
) -> tuple[float | NDArray[np.float64], float | NDArray[np.float64], float | NDArray[np.float64]]:
    """IQM along `axis` (seeds) with a percentile-bootstrap confidence interval.

    Runs (indices along `axis`) are resampled with replacement `n_boot` times; the same resampled
    run indices are used for every slice of the remaining axes, so e.g. `x` of shape
    `(seeds, phases)` keeps each run's phases together (one bootstrap of runs, read per phase).
    The interval is the `(1-c)/2` and `(1+c)/2` percentiles of the resampled IQMs.

    NaNs are dropped per slice inside each resample (see `iqm`). A slice with fewer than two
    finite values gets NaN bounds: resampling one run gives a zero-width, meaningless interval.

    Returns:
      (iqm, low, high), floats for 1-D input, else arrays over the remaining axes.
    """
    a = np.moveaxis(np.asarray(x, dtype=np.float64), axis, 0)
    a = np.where(np.isfinite(a), a, np.nan)
    n_runs = a.shape[0]
    point = _iqm_sorted(np.sort(a, axis=0), np.isfinite(a).sum(axis=0))
    if n_runs == 0:
        nan = np.full(a.shape[1:], np.nan)
        return _scalar(point), _scalar(nan), _scalar(nan)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n_runs, size=(n_runs, n_boot))
    r = a[idx]  # (runs, n_boot, ...): resample axis first so _iqm_sorted reduces it
    boot = _iqm_sorted(np.sort(r, axis=0), np.isfinite(r).sum(axis=0))  # (n_boot, ...)
    alpha = (1.0 - confidence) / 2.0
    with warnings.catch_warnings():  # all-NaN slices are expected (and masked below)
        warnings.simplefilter("ignore", RuntimeWarning)
        low, high = np.nanpercentile(boot, [100 * alpha, 100 * (1 - alpha)], axis=0)
    few = np.isfinite(a).sum(axis=0) < 2
    low, high = np.where(few, np.nan, low), np.where(few, np.nan, high)
    return _scalar(point), _scalar(low), _scalar(high)
