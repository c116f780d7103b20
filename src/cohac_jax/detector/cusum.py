"""A context detector with a calibrated sequential test (`DetectorConfig.kind = "cusum"`): beyond the thesis.

Every module is a Gaussian next-state model p_i(s' | s, a) = N(s + f_i(s, a), diag(var_i)): the mean is the
thesis's residual predictor, `var_i` a per-dimension variance. Evidence is accumulated per primitive step as
log-likelihood ratios against the active module a, CUSUM-style (Page 1954), as MBCD does (Alegre et al. 2021):

  W_i   = max(0, W_i   + log p_i(s') - log p_a(s') - k)                   for every other live module i
  W_new = max(0, W_new + theta * 0.5 * sum_d (z_d^2 - c^2) - k)           z = (s' - mean_a) / std_a

W_new tests "a mode no module knows": its alternative is MBCD's, the active module's density moved c standard
deviations (`cusum_new_sigmas`) in every dimension. When the largest statistic crosses h the detector switches
to that module, or spawns a fresh one (while fewer than `known_modes` / `max_modules` are live); all
statistics restart at 0 and the rows collected since the last window step are dropped (their tail is the
detection delay, already in the new mode: the old module must not learn from them).

The threshold, from the target false-alarm rate alpha per step (`cusum_false_alarm`) and K = `max_modules`
statistics (the M - 1 other slots and W_new):  h = log(K / alpha).
Why: if the active module's density is the true one, exp(log p_i - log p_a) has mean 1 for any density p_i, so
each W_i is a CUSUM of likelihood-ratio increments and its mean time to a false alarm is >= e^h (Lorden 1971;
the bound holds for Markov data too, since each increment is a conditional likelihood ratio). W_new's
alternative is not a density, so its increment is scaled by theta, the root in (0, 1) of -log(1 - theta) =
theta c^2: with z ~ N(0, I), E[exp(theta * 0.5 * sum(z^2 - c^2))] = 1, which gives it the same bound (theta is
independent of the dimension; c = 2 gives theta = 0.98). K statistics alarm at a rate of at most about
K e^-h = alpha per step (a union bound). The drift allowance k >= 0 only lowers every statistic, so the bound
stands; it keeps small persistent likelihood gaps (one linear model fitting a corner of the state space a bit
better than another) from adding up over thousands of quiet steps. Assumptions the bound needs and the
pendulum breaks: Gaussian residuals, independent over steps given the state, with the variance the module
estimated; the pendulum is deterministic, so residuals are model error, correlated in time. The realised
false-alarm rate is therefore measured (tests/test_detector_cusum.py, docs/design.md), not assumed.

Learning happens only at the window step (`update`), as in the thesis's detector: the active module's variance
moves toward the window's mean squared residual *before* it trains (an out-of-sample error: an exponential
average, weight `VAR_EMA`; a module's first window sets it), then its mean takes 2n / batch_size Adam steps on
the Gaussian negative log-likelihood (the squared error weighted by 1 / var). No statistic is tested until the
first module has trained for `warmup_windows` windows and the active one for `cusum_settle_windows` (a fresh
module's density says nothing yet); a module joins the tests of others once it has trained that long too.
Test episodes (`observe(..., record=False)`) switch among live modules but never spawn.

Same single-run, jittable, vmappable functions as `detector.tracker.Detector` (the `hac.acting.Tracker` protocol), so
every detector agent and the moduled level at any height can use it; its numeric fields ride in `CusumHyper` (traced
per run, for populations).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from cohac_jax import replay
from cohac_jax.detector.config import DetectorConfig
from cohac_jax.detector.slots import select, set_slot, slot
from cohac_jax.detector.tracker import Detector, Window

Array = jax.Array
PyTree = Any

# DetectorConfig fields this detector traces per run (a population varies them without recompiling)
HYPER_FIELDS = (
    "lr",
    "warmup_windows",
    "cusum_false_alarm",
    "cusum_new_sigmas",
    "cusum_drift",
    "cusum_settle_windows",
    "cusum_min_std",
)
# Weight of a window's squared residuals in a module's variance estimate (about a 2-window memory: it follows
# the mean model as it improves, and one odd window moves it by half)
VAR_EMA = 0.5


def threshold(max_modules: int, false_alarm: float) -> float:
    """h = log(K / alpha) with K = max_modules statistics (see the module docstring)."""
    return math.log(max(max_modules, 1) / false_alarm)


def new_mode_theta(c: float) -> float:
    """The root theta in (0, 1) of -log(1 - theta) = theta c^2 (c > 1), by bisection."""
    lo, hi = 1e-12, 1.0 - 1e-12
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if -math.log1p(-mid) < mid * c * c:
            lo = mid
        else:
            hi = mid
    return lo


@struct.dataclass
class CusumHyper:
    """One run's numeric CUSUM parameters (float32 / int32 scalars in the state) and the derived h, theta."""

    lr: Array
    warmup_windows: Array  # int32
    settle_windows: Array  # int32
    h: Array  # log(K / alpha)
    theta: Array  # scale of W_new's increment
    c2: Array  # cusum_new_sigmas ** 2
    drift: Array  # k
    min_var: Array  # cusum_min_std ** 2

    @classmethod
    def of(cls, cfg: DetectorConfig) -> CusumHyper:
        f = lambda v: jnp.asarray(v, jnp.float32)
        i = lambda v: jnp.asarray(v, jnp.int32)
        return cls(
            lr=f(cfg.lr),
            warmup_windows=i(cfg.warmup_windows),
            settle_windows=i(cfg.cusum_settle_windows),
            h=f(threshold(cfg.max_modules, cfg.cusum_false_alarm)),
            theta=f(new_mode_theta(cfg.cusum_new_sigmas)),
            c2=f(cfg.cusum_new_sigmas**2),
            drift=f(cfg.cusum_drift),
            min_var=f(cfg.cusum_min_std**2),
        )


@struct.dataclass
class CusumState:
    params: PyTree  # mean models, leaves (max_modules, ...)
    opt_state: optax.OptState
    var: Array  # float32 (max_modules, obs_dim): per-dimension variances
    n_trained: Array  # int32 (max_modules,): windows each module trained on
    live: Array  # bool (max_modules,)
    active: Array  # int32
    stat: Array  # float32 (max_modules,): W_i (0 for the active and non-live slots)
    stat_new: Array  # float32: W_new
    window: Window
    buffer: replay.Buffer | None  # persistent-buffer variant only
    n_windows: Array  # int32: window steps done
    switches: Array  # int32: switches and spawns since the last window step
    spawned: Array  # bool: a spawn since the last window step
    last_window_active: Array  # int32
    last_window_loss: Array  # float32: the active module's mean 0.5 ||s' - mean||^2 on the window, before training
    last_window_n_live: Array  # int32
    last_window_spawned: Array  # bool
    last_window_switches: Array  # int32
    hp: CusumHyper = None  # type: ignore[assignment]

    @property
    def lam(self) -> Array:
        """All statistics (W_i, W_new) along the last axis: what the protocol's divergence check reads."""
        return jnp.concatenate([self.stat, self.stat_new[..., None]], axis=-1)


@dataclass(frozen=True)
class CusumDetector(Detector):
    """Static structure of a CUSUM detector. It shares the thesis detector's structure (`net`, `predict`, `tx`,
    `window_full`, `maybe_update` and the protocol's properties) and replaces its state and its tests. Fields
    of `DetectorConfig` it reads: max_modules, known_modes, window, batch_size, hidden, persistent_buffer,
    buffer_size, and the traced `HYPER_FIELDS`."""

    cfg: DetectorConfig = field(default_factory=lambda: DetectorConfig(kind="cusum"))

    def window_record(self, state: CusumState) -> dict[str, Array]:
        return {
            "active": state.last_window_active,
            "loss": state.last_window_loss,
            "n_live": state.last_window_n_live,
            "spawned": state.last_window_spawned,
            "switches": state.last_window_switches,
        }

    # --- densities ----------------------------------------------------------------------------------
    def log_probs(self, state: CusumState, obs: Array, action: Array, next_obs: Array) -> tuple[Array, Array]:
        """Every slot's log p_i(next_obs) (M,) and squared standardised residuals (M, obs_dim) of one step."""
        mean = jax.vmap(lambda p: self.predict(p, obs, action))(state.params)
        var = jnp.maximum(state.var, state.hp.min_var)
        z2 = jnp.square(next_obs - mean) / var
        logp = -0.5 * jnp.sum(jnp.log(2 * jnp.pi * var) + z2, axis=-1)
        return logp, z2

    # --- init ---------------------------------------------------------------------------------------
    def init(self, key: Array) -> CusumState:
        """Module 0 live and active, every statistic 0, an empty window. Networks, Adam states, window and ring
        are the thesis detector's (same shapes and initial values for the same key)."""
        M = self.cfg.max_modules
        base = super().init(key)
        zi, zf = jnp.zeros((), jnp.int32), jnp.zeros((), jnp.float32)
        return CusumState(
            params=base.params,
            opt_state=base.opt_state,
            var=jnp.ones((M, self.obs_dim), jnp.float32),
            n_trained=jnp.zeros((M,), jnp.int32),
            live=base.live,
            active=zi,
            stat=jnp.zeros((M,), jnp.float32),
            stat_new=zf,
            window=base.window,
            buffer=base.buffer,
            n_windows=zi,
            switches=zi,
            spawned=jnp.zeros((), bool),
            last_window_active=zi,
            last_window_loss=zf,
            last_window_n_live=jnp.ones((), jnp.int32),
            last_window_spawned=jnp.zeros((), bool),
            last_window_switches=zi,
            hp=CusumHyper.of(self.cfg),
        )

    # --- per step -----------------------------------------------------------------------------------
    def observe(
        self, state: CusumState, obs: Array, action: Array, next_obs: Array, valid=True, record=True
    ) -> CusumState:
        """Accumulate one transition's evidence, maybe switch or spawn, and append it to the window (when
        `record`; `record=False`: no window, no spawn). `valid` False: nothing changes. Never learns."""
        cfg, hp, M = self.cfg, state.hp, self.cfg.max_modules
        a = state.active
        logp, z2 = self.log_probs(state, obs, action, next_obs)
        slots = jnp.arange(M)
        settled = state.n_trained >= hp.settle_windows
        testing = (state.n_windows >= hp.warmup_windows) & settled[a]
        others = state.live & settled & (slots != a) & testing
        stat = jnp.where(others, jnp.maximum(0.0, state.stat + logp - logp[a] - hp.drift), 0.0)
        can_spawn = testing & (jnp.sum(state.live) < cfg.spawn_cap) & (record is not False)
        llr_new = hp.theta * 0.5 * jnp.sum(z2[a] - hp.c2)
        stat_new = jnp.where(can_spawn, jnp.maximum(0.0, state.stat_new + llr_new - hp.drift), 0.0)

        j = jnp.argmax(stat).astype(jnp.int32)
        spawn = (stat_new > hp.h) & (stat_new >= stat[j])
        switch = (stat[j] > hp.h) & ~spawn
        fresh = jnp.argmin(state.live).astype(jnp.int32)  # first non-live slot (spawn implies one exists)
        active = jnp.where(spawn, fresh, jnp.where(switch, j, a))
        changed = spawn | switch
        valid = jnp.asarray(valid, bool)
        keep = lambda new, old: jnp.where(valid, new, old)
        out = state.replace(
            active=keep(active, a),
            live=keep(state.live | (spawn & (slots == fresh)), state.live),
            stat=keep(jnp.where(changed, 0.0, stat), state.stat),
            stat_new=keep(jnp.where(changed, 0.0, stat_new), state.stat_new),
            switches=state.switches + (valid & changed).astype(jnp.int32),
            spawned=state.spawned | (valid & spawn),
        )
        if record is False:  # static: the window is not touched, so it never joins a batched carry
            return out
        w = state.window
        count = jnp.where(valid & changed, 0, w.count)  # drop the rows since the last window step
        write = valid & jnp.asarray(record, bool) & (count < cfg.window)
        pos = jnp.where(write, count, cfg.window)  # out of bounds: dropped
        window = Window(
            w.obs.at[pos].set(obs, mode="drop"),
            w.action.at[pos].set(action, mode="drop"),
            w.next_obs.at[pos].set(next_obs, mode="drop"),
            count + write.astype(jnp.int32),
        )
        return out.replace(window=window)

    # --- per window (`update` / `maybe_update` are the thesis detector's: they call `_update`) --------
    def _train(self, params, opt, var, sample, key, n_rows, hp):  # type: ignore[override]
        """2 * n_rows / batch_size Adam steps (at least 1) on the Gaussian NLL with the variance held fixed."""
        n_steps = jnp.maximum(1, 2 * n_rows // self.cfg.batch_size)
        inv = 1.0 / jnp.maximum(var, hp.min_var)

        def batch_loss(p, batch):
            obs, action, next_obs = batch
            return 0.5 * jnp.mean(jnp.sum(jnp.square(next_obs - self.predict(p, obs, action)) * inv, axis=-1))

        def step(carry, x):
            (p, o), (i, k) = carry, x
            direction, o_new = self.tx.update(jax.grad(batch_loss)(p, sample(k)), o, p)
            p_new = jax.tree_util.tree_map(lambda v, u: v - hp.lr * u, p, direction)
            return select(i < n_steps, (p_new, o_new), (p, o)), None

        xs = (jnp.arange(self.n_minibatches), jax.random.split(key, self.n_minibatches))
        return jax.lax.scan(step, (params, opt), xs)[0]

    def _update(self, state: CusumState, key: Array) -> CusumState:
        cfg, hp, a, w = self.cfg, state.hp, state.active, state.window
        rows = jnp.arange(cfg.window) < w.count
        n = jnp.maximum(w.count, 1)
        pa = slot(state.params, a)
        sq = jnp.square(w.next_obs - self.predict(pa, w.obs, w.action))  # (n, obs_dim), before training
        mse = jnp.sum(jnp.where(rows[:, None], sq, 0.0), axis=0) / n
        var_a = jnp.where(state.n_trained[a] == 0, mse, (1 - VAR_EMA) * state.var[a] + VAR_EMA * mse)
        var_a = jnp.maximum(var_a, hp.min_var)

        def sample_window(k):
            idx = jax.random.randint(k, (cfg.batch_size,), 0, n)
            return w.obs[idx], w.action[idx], w.next_obs[idx]

        buffer, sample = state.buffer, sample_window
        if cfg.persistent_buffer:
            window_rows = dict(obs=w.obs, action=w.action, next_obs=w.next_obs)
            buffer = replay.add(buffer, window_rows, rows, jnp.full((cfg.window,), a, jnp.int32))

            def sample(k):
                b = replay.sample(buffer, k, cfg.batch_size, a)
                return b["obs"], b["action"], b["next_obs"]

        p_new, o_new = self._train(pa, slot(state.opt_state, a), var_a, sample, key, w.count, hp)
        return state.replace(
            params=set_slot(state.params, a, p_new),
            opt_state=set_slot(state.opt_state, a, o_new),
            var=state.var.at[a].set(var_a),
            n_trained=state.n_trained.at[a].add(1),
            window=w.replace(count=jnp.zeros((), jnp.int32)),
            buffer=buffer,
            n_windows=state.n_windows + 1,
            switches=jnp.zeros((), jnp.int32),
            spawned=jnp.zeros((), bool),
            last_window_active=a,
            last_window_loss=0.5 * jnp.sum(mse),
            last_window_n_live=jnp.sum(state.live).astype(jnp.int32),
            last_window_spawned=state.spawned,
            last_window_switches=state.switches,
        )
