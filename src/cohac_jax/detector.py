"""The context detector of CoHAC (thesis section 4.2, Algorithms 4.1 and 4.2) as pure single-run functions.

A detector keeps up to `max_modules` next-state predictors T_i(s, a) -> s' (one per detected mode), stacked
along a leading module axis, each with its own Adam state, a `live` mask and the index of the `active` one.

  `observe`       one primitive transition (Alg 4.1 lines 6-16): every live module's Huber loss, normalised to
                  unit mean over the live modules, immediate score softmax(-L / (2 sigma^2)), smoothed scores
                  lambda_i += alpha * (score_i - lambda_i), switch rule lambda_j > lambda_active + phi; the
                  transition is appended to the window. Never learns.
  `update`        the window step (Alg 4.1 lines 17-32, TrainModule = Alg 4.2): train a candidate on the window,
                  score live modules and candidate on the window's mean losses, switch rule, keep the candidate
                  only if it became active (else reset it to its initial values), train the active module, empty
                  the window. This is the *only* learning step: a caller that must not learn (test episodes)
                  calls `observe(..., record=False)` and never `update`, which scores and switches only.
  `maybe_update`  `update` when the window is full, else nothing.

Everything is jittable and vmappable: a batch of runs is `jax.vmap` of these functions over states, keys and
transitions. Loops are `lax.scan`s, data-dependent branches are `lax.cond`/`where`, shapes are static.

Interpretations of the thesis (see also `DetectorConfig`):
  * lambda starts as a distribution over the live set (1 on module 0), not 0: Alg 4.1 line 2 says 0, but with one
    live module nothing competes with it, so the two only differ in a transient, and this way the lambdas of the
    live modules are a distribution at every step. Non-live slots always have lambda 0.
  * Alg 4.1 line 21 updates lambda "using equation 4.3", which is the immediate score itself (line 10 names the
    alpha rule explicitly), and section 4.2.2 says the window average "inherently accounts for temporal
    continuity". So the window scores replace lambda (`window_alpha = 1`); `window_alpha = alpha` gives the
    smoothed reading. With a small alpha a fresh candidate (lambda 0) could never overtake the active module
    (lambda near 1) by phi in one window, so that reading cannot spawn modules.
  * The candidate competes with lambda 0 before its window score; if it is rejected its lambda goes back to 0 and
    the lambdas of the live modules are renormalised to sum to 1.
  * The switch rule at the window step ranges over live modules and the candidate (line 24 says i in M, but
    line 27 tests whether m became active).
  * The Huber loss is applied to the Euclidean norm of the prediction error (eq 4.2: a = ||s - s_hat||).
  * The window is assigned as a whole to the module active after the window step: it trains on it, and in the
    persistent-buffer variant (figure 5.13) it is appended to that module's ring.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from cohac_jax import replay
from cohac_jax.config import _Base, _choice, _fail, _float, _int
from cohac_jax.networks import MLP

Array = jax.Array
PyTree = Any


# ----------------------------------------------------------------------------------------------
# Configuration
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DetectorConfig(_Base):
    """Hyper-parameters of the context detector. Defaults are chosen for the pendulum: obs
    [cos th, sin th, thdot], 1-d torque in [-2, 2], 0.02 s per action, modes switch every 200 episodes
    (at least about 10^4 primitive steps once episodes are short, 2 * 10^5 while they last 1000 steps)."""

    # Static number of module slots. The thesis's known-modes pendulum has 2 modes (torque sign).
    max_modules: int = 2
    # None: number of modes unknown, a candidate every window while fewer than max_modules are live
    # (thesis 5.4.1). An int m: stop spawning at m live modules.
    known_modes: int | None = None
    # n primitive transitions per window: much shorter than a mode block (>= 10^4 steps) so a window almost
    # always sees one mode, and half of a 1000-step early episode so modules get 2 updates per episode.
    window: int = 500
    # TrainModule minibatch; 2 * window / batch_size = 40 Adam steps per trained module per window.
    batch_size: int = 25
    # Adam step size. The tension: a fresh candidate must fit one window well enough to beat the stale module
    # of the previous mode, while the established modules must settle near their floor. Measured on
    # random-action pendulum streams (modes every 20 episodes): with 1e-2 the global linear modules stay
    # jitter-limited (window loss ~1.6e-4) and candidates fitted to one window beat them inside a mode, so
    # with 5 allowed and 2 real modes 3-5 go live; 3e-3 and 1e-3 give exactly 2 and 99.5% matched accuracy.
    # The 3-mode mass set is harder: with these defaults masses 1 and 50 share a module (2 live, 70%);
    # sigma = 0.2 with batch_size = 10 finds all 3 (93%), but then 1 of 3 torque-sign runs with 5 allowed
    # spawned a third module. (Those streams had windows aligned with episodes; see `Detector.update`.)
    lr: float = 3e-3
    # Per-step smoothing of lambda: a time constant of 1 / alpha = 50 steps, 10x shorter than a window, long
    # enough to average over the steps where torque is near 0 and all modules predict alike.
    alpha: float = 0.02
    # Smoothing of lambda at the window step (1: the window score replaces lambda; see the module docstring).
    window_alpha: float = 1.0
    # Switch margin on lambda (in [0, 1]): the newcomer must lead by 0.2. At the window step with two
    # modules this means a normalised-loss gap d with tanh(d / (2 sigma^2)) > phi, i.e. a candidate must
    # have a loss at least ~20% below the active module's on the same window.
    phi: float = 0.2
    # Softmax temperature on unit-mean losses: with 2 modules, loss 0 vs 2 gives scores 0.98 / 0.02.
    sigma: float = 0.5
    # Huber threshold on the error norm: per-step errors of pendulum predictions are below ~0.5 (thdot
    # changes by at most ~0.6 per step), so this is MSE except on rare outliers (edge states, resets).
    delta: float = 1.0
    # The first module trains alone for 20 windows (10^4 steps, about 10 early episodes, all in mode 0), long
    # enough to converge so that candidates don't split the first mode.
    warmup_windows: int = 20
    # () = linear predictor (the thesis's choice where it did as well as the MLP); e.g. (128, 128, 128).
    hidden: tuple[int, ...] = ()
    # Figure 5.13 variant: every module keeps a ring of the windows assigned to it and trains from it.
    persistent_buffer: bool = False
    # Ring size per module for that variant (100 windows); it rides in the detector state, so keep it modest.
    buffer_size: int = 50_000
    # Readings where the thesis is silent (measured on `cohac detector-bench`; see docs/design.md):
    # per-step scores normalise the losses to unit mean over the live modules at every step ("step"), or by one
    # scalar per window, the live modules' mean loss over the previous window ("window")
    normalise: str = "step"
    # "residual": s' = s + f(s, a); "direct": s' = f(s, a) (the thesis's T_i(s, a) -> s')
    predict: str = "residual"
    # close the window at every episode end too (modes change only between episodes), so no window mixes modes
    close_at_episode_end: bool = False
    # Which detector: "softmax" (the thesis's, this module) or "cusum" (a calibrated sequential test of Gaussian
    # next-state models, `detector_cusum`). The cusum_* fields below are read by "cusum" only.
    kind: str = "softmax"
    # Target false alarms per primitive step; the threshold is h = log(max_modules / cusum_false_alarm).
    cusum_false_alarm: float = 1e-5
    # The new-mode alternative: the active module's density moved this many standard deviations (MBCD: 2).
    cusum_new_sigmas: float = 2.0
    # Drift allowance k (nats per step) subtracted from every statistic's increment.
    cusum_drift: float = 0.0
    # Windows a module trains before its density is tested (against others, or as the active one).
    cusum_settle_windows: int = 2
    # Floor on every per-dimension standard deviation (obs units).
    cusum_min_std: float = 1e-3
    # The window step's spawn / switch test (kind "softmax"): "thesis" (a fresh candidate's in-sample window loss)
    # or "action" (does the window's response to the action match a module's? `detector_action`; beyond the
    # thesis). Both fields were added after runs existed: checkpoint.NEUTRAL_FIELDS keeps old fingerprints.
    spawn_test: str = "thesis"
    # "action": a module explains a window while its control-Jacobian mismatch rho (in [0, 1]) is below this.
    action_rho: float = 0.5
    # "action": the obs rows rho reads (() = all). The pendulum's (2,) = thdot: a torque moves the velocity within
    # a step; a linear module's action coefficients in the cos/sin rows are artifacts of the state nonlinearity
    # under a state-dependent policy and swamp the response of a 50 kg pendulum (docs/design.md). Added after runs
    # existed: checkpoint.NEUTRAL_FIELDS keeps old fingerprints.
    action_rows: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if isinstance(self.hidden, list):
            object.__setattr__(self, "hidden", tuple(self.hidden))
        if isinstance(self.action_rows, list):
            object.__setattr__(self, "action_rows", tuple(self.action_rows))
        _int(self, "max_modules", 1, 64)
        km = self.known_modes
        if km is not None and (not isinstance(km, int) or isinstance(km, bool) or not 1 <= km <= self.max_modules):
            _fail("DetectorConfig", "known_modes", km, f"None or an int in [1, max_modules = {self.max_modules}]")
        _int(self, "window", 1, 10_000_000)
        _int(self, "batch_size", 1, 2 * self.window)
        _float(self, "lr", 0.0, 1.0, lo_open=True)
        _float(self, "alpha", 0.0, 1.0)
        _float(self, "window_alpha", 0.0, 1.0)
        _float(self, "phi", 0.0, 1.0)
        _float(self, "sigma", 0.0, 1e6, lo_open=True)
        _float(self, "delta", 0.0, 1e6, lo_open=True)
        _int(self, "warmup_windows", 0)
        if not (isinstance(self.hidden, tuple) and all(isinstance(h, int) and h > 0 for h in self.hidden)):
            _fail("DetectorConfig", "hidden", self.hidden, "a tuple of positive ints")
        if not isinstance(self.persistent_buffer, bool):
            _fail("DetectorConfig", "persistent_buffer", self.persistent_buffer, "True or False")
        _choice(self, "normalise", ("step", "window"))
        _choice(self, "predict", ("residual", "direct"))
        if not isinstance(self.close_at_episode_end, bool):
            _fail("DetectorConfig", "close_at_episode_end", self.close_at_episode_end, "True or False")
        # checked whether or not the variant is on, so a bad value never waits to surprise a later run
        _int(self, "buffer_size", self.window if self.persistent_buffer else 1, 100_000_000)
        _choice(self, "kind", ("softmax", "cusum"))
        _float(self, "cusum_false_alarm", 0.0, 1.0, lo_open=True, hi_open=True)
        _float(self, "cusum_new_sigmas", 1.0, 100.0, lo_open=True)
        _float(self, "cusum_drift", 0.0, 1e6)
        _int(self, "cusum_settle_windows", 0)
        _float(self, "cusum_min_std", 0.0, 1e6, lo_open=True)
        _choice(self, "spawn_test", ("thesis", "action"))
        _float(self, "action_rho", 0.0, 1.0, lo_open=True, hi_open=True)
        rows = self.action_rows
        if not (
            isinstance(rows, tuple)
            and all(isinstance(r, int) and not isinstance(r, bool) and r >= 0 for r in rows)
            and len(set(rows)) == len(rows)
        ):
            _fail("DetectorConfig", "action_rows", rows, "a tuple of distinct non-negative ints (obs rows; () = all)")
        if self.spawn_test == "action" and (self.persistent_buffer or self.kind != "softmax"):
            _fail("DetectorConfig", "spawn_test", self.spawn_test, "'thesis' with persistent_buffer or kind != softmax")

    @property
    def spawn_cap(self) -> int:
        """Live modules beyond which no candidate is trained."""
        return self.max_modules if self.known_modes is None else self.known_modes


# ----------------------------------------------------------------------------------------------
# State
# ----------------------------------------------------------------------------------------------
# DetectorConfig fields that are traced per run (a population varies them without recompiling)
HYPER_FIELDS = ("lr", "alpha", "window_alpha", "phi", "sigma", "delta", "warmup_windows")


@struct.dataclass
class DetectorHyper:
    """One run's numeric detector hyper-parameters: float32 scalars in the state, not static config."""

    lr: Array
    alpha: Array
    window_alpha: Array
    phi: Array
    sigma: Array
    delta: Array
    warmup_windows: Array  # int32

    @classmethod
    def of(cls, cfg: DetectorConfig) -> DetectorHyper:
        f = lambda name: jnp.asarray(getattr(cfg, name), jnp.float32)
        return cls(*(f(n) for n in HYPER_FIELDS[:-1]), jnp.asarray(cfg.warmup_windows, jnp.int32))


@struct.dataclass
class Window:
    """The last n transitions (rows [0, count) are filled)."""

    obs: Array  # (n, obs_dim)
    action: Array  # (n, action_dim)
    next_obs: Array  # (n, obs_dim)
    count: Array  # int32


@struct.dataclass
class DetectorState:
    params: PyTree  # leaves (max_modules, ...)
    opt_state: optax.OptState  # leaves (max_modules, ...)
    init_params: PyTree  # each slot's initial values, restored when a rejected candidate is reset
    live: Array  # bool (max_modules,)
    active: Array  # int32
    lam: Array  # float32 (max_modules,): smoothed scores, a distribution over the live slots, 0 elsewhere
    window: Window
    buffer: replay.Buffer | None  # persistent-buffer variant only: one ring per slot
    n_windows: Array  # int32: window updates done
    # metrics of the last window update
    last_window_active: Array  # int32: active module after the update
    last_window_loss: Array  # float32: its mean Huber loss on the window (before it trained on it)
    last_window_losses: Array  # float32 (max_modules,): every slot's mean window loss (a candidate's after training)
    last_window_n_live: Array  # int32
    last_window_spawned: Array  # bool: a candidate went live
    loss_scale: Array = None  # type: ignore[assignment]  # float32: live modules' mean loss on the last window
    hp: DetectorHyper = None  # type: ignore[assignment]  # set by `Detector.init`


def _slot(tree: PyTree, i: Array) -> PyTree:
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def _set_slot(tree: PyTree, i: Array, sub: PyTree) -> PyTree:
    return jax.tree_util.tree_map(lambda x, y: x.at[i].set(y), tree, sub)


def _select(pred: Array, a: PyTree, b: PyTree) -> PyTree:
    return jax.tree_util.tree_map(lambda x, y: jnp.where(pred, x, y), a, b)


# ----------------------------------------------------------------------------------------------
# The detector
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Detector:
    """Static structure of a detector. Modules predict s' = s + f_i(s, a): the residual form starts every
    module at the identity (f's output layer is initialised near 0), and one pendulum action changes the
    state by little, so f has a small target whose scale doesn't depend on where the pendulum is."""

    obs_dim: int
    action_dim: int
    cfg: DetectorConfig = field(default_factory=DetectorConfig)

    def __post_init__(self) -> None:
        if self.cfg.action_rows and max(self.cfg.action_rows) >= self.obs_dim:
            _fail("DetectorConfig", "action_rows", self.cfg.action_rows, f"obs rows below obs_dim = {self.obs_dim}")

    @property
    def net(self) -> MLP:
        return MLP(self.cfg.hidden, self.obs_dim)

    # --- what HAC's episode loop needs (the `hac.Tracker` protocol) ----------------------------------
    @property
    def n_modules(self) -> int:
        return self.cfg.max_modules

    @property
    def window(self) -> int:
        return self.cfg.window

    def active(self, state: DetectorState) -> Array:
        return state.active

    def window_record(self, state: DetectorState) -> dict[str, Array]:
        """What the results store logs for each closed window."""
        return {
            "active": state.last_window_active,
            "loss": state.last_window_loss,
            "n_live": state.last_window_n_live,
            "spawned": state.last_window_spawned,
        }

    @property
    def tx(self) -> optax.GradientTransformation:
        """Adam's direction; the step size is the traced `hp.lr` (optax.adam(lr) = scale_by_adam, scale(-lr))."""
        return optax.scale_by_adam()

    def hyper(self, hp: DetectorHyper | None) -> DetectorHyper:
        return DetectorHyper.of(self.cfg) if hp is None else hp

    @property
    def n_minibatches(self) -> int:
        """TrainModule's 2n / batch_size minibatches per full window (at least 1)."""
        return max(1, 2 * self.cfg.window // self.cfg.batch_size)

    # --- predictions and losses ---------------------------------------------------------------------
    def predict(self, params: PyTree, obs: Array, action: Array) -> Array:
        """One module's predicted next state (any leading batch shape)."""
        out = self.net.apply(params, jnp.concatenate([obs, action], axis=-1))
        return out if self.cfg.predict == "direct" else obs + out

    def huber(self, err: Array, hp: DetectorHyper | None = None) -> Array:
        """Eq 4.2 on the Euclidean norm of the last axis of `err` (safe gradient at 0)."""
        d = self.hyper(hp).delta
        sq = jnp.sum(jnp.square(err), axis=-1)
        big = sq > d * d
        norm = jnp.sqrt(jnp.where(big, sq, d * d))
        return jnp.where(big, d * (norm - 0.5 * d), 0.5 * sq)

    def loss(self, params: PyTree, obs: Array, action: Array, next_obs: Array, hp: DetectorHyper | None = None):
        """One module's Huber loss per transition."""
        return self.huber(next_obs - self.predict(params, obs, action), hp)

    def module_losses(
        self, params: PyTree, obs: Array, action: Array, next_obs: Array, hp: DetectorHyper | None = None
    ) -> Array:
        """Every slot's loss: shape (max_modules, *batch)."""
        return jax.vmap(lambda p: self.loss(p, obs, action, next_obs, hp))(params)

    def scores(self, losses: Array, mask: Array, hp: DetectorHyper | None = None, scale: Array | None = None) -> Array:
        """Eq 4.3 over the slots in `mask`: losses divided by `scale` (default: their mean over the mask, so unit
        mean), then softmax(-L / (2 sigma^2)); 0 outside the mask."""
        m = mask.astype(losses.dtype)
        mean = jnp.sum(jnp.where(mask, losses, 0.0)) / jnp.maximum(jnp.sum(m), 1.0) if scale is None else scale
        normed = losses / jnp.maximum(mean, jnp.finfo(losses.dtype).tiny)
        logits = jnp.where(mask, -normed / (2.0 * self.hyper(hp).sigma ** 2), -jnp.inf)
        return jax.nn.softmax(logits)

    def _switch(self, lam: Array, mask: Array, active: Array, phi: Array) -> Array:
        j = jnp.argmax(jnp.where(mask, lam, -jnp.inf)).astype(jnp.int32)
        return jnp.where(lam[j] > lam[active] + phi, j, active)

    # --- init ---------------------------------------------------------------------------------------
    def init(self, key: Array) -> DetectorState:
        """Module 0 live and active with lambda 1 (see the module docstring), an empty window."""
        M, n, cfg = self.cfg.max_modules, self.cfg.window, self.cfg
        x = jnp.zeros(self.obs_dim + self.action_dim)
        params = jax.vmap(lambda k: self.net.init(k, x))(jax.random.split(key, M))
        first = jnp.arange(M) == 0
        window = Window(
            jnp.zeros((n, self.obs_dim)),
            jnp.zeros((n, self.action_dim)),
            jnp.zeros((n, self.obs_dim)),
            jnp.zeros((), jnp.int32),
        )
        buffer = None
        if cfg.persistent_buffer:
            row = dict(obs=jnp.zeros(self.obs_dim), action=jnp.zeros(self.action_dim), next_obs=jnp.zeros(self.obs_dim))
            buffer = replay.init(row, cfg.buffer_size, M)
        zero_i = jnp.zeros((), jnp.int32)
        return DetectorState(
            params=params,
            opt_state=jax.vmap(self.tx.init)(params),
            init_params=params,
            live=first,
            active=zero_i,
            lam=first.astype(jnp.float32),
            window=window,
            buffer=buffer,
            n_windows=zero_i,
            last_window_active=zero_i,
            last_window_loss=jnp.zeros((), jnp.float32),
            last_window_losses=jnp.zeros((M,), jnp.float32),
            last_window_n_live=jnp.ones((), jnp.int32),
            last_window_spawned=jnp.zeros((), bool),
            loss_scale=jnp.zeros((), jnp.float32),
            hp=DetectorHyper.of(cfg),
        )

    # --- per step (Alg 4.1 lines 6-16) --------------------------------------------------------------
    def observe(
        self, state: DetectorState, obs: Array, action: Array, next_obs: Array, valid=True, record=True
    ) -> DetectorState:
        """Score one transition, maybe switch, and append it to the window (if `record` and the window has
        room: call `maybe_update` after every `observe`). `valid` False: nothing changes. Never learns."""
        cfg, hp = self.cfg, state.hp
        losses = self.module_losses(state.params, obs, action, next_obs, hp)
        # "window": one scalar per window (per step until a window has closed)
        scale = None if cfg.normalise == "step" else jnp.where(state.loss_scale > 0, state.loss_scale, jnp.mean(losses))
        score = self.scores(losses, state.live, hp, scale)
        lam = jnp.where(state.live, state.lam + hp.alpha * (score - state.lam), 0.0)
        lam = lam / jnp.sum(lam)  # a no-op up to rounding: keeps float32 drift from accumulating
        active = self._switch(lam, state.live, state.active, hp.phi)

        valid = jnp.asarray(valid, bool)
        if record is False:  # static: the window is not touched at all, so it never joins a batched carry
            return state.replace(lam=jnp.where(valid, lam, state.lam), active=jnp.where(valid, active, state.active))
        w = state.window
        write = valid & jnp.asarray(record, bool) & (w.count < cfg.window)
        pos = jnp.where(write, w.count, cfg.window)  # out of bounds: dropped
        window = Window(
            w.obs.at[pos].set(obs, mode="drop"),
            w.action.at[pos].set(action, mode="drop"),
            w.next_obs.at[pos].set(next_obs, mode="drop"),
            w.count + write.astype(jnp.int32),
        )
        return state.replace(
            lam=jnp.where(valid, lam, state.lam), active=jnp.where(valid, active, state.active), window=window
        )

    def window_full(self, state: DetectorState) -> Array:
        return state.window.count >= self.cfg.window

    @property
    def closes_at_episode_end(self) -> bool:
        """`hac.collect` then closes a pending window after every training episode (`window_pending`)."""
        return self.cfg.close_at_episode_end

    def window_pending(self, state: DetectorState) -> Array:
        return state.window.count > 0

    # --- TrainModule (Alg 4.2) ----------------------------------------------------------------------
    def _train(
        self, params: PyTree, opt: optax.OptState, sample, key: Array, n_rows: Array, hp: DetectorHyper
    ) -> tuple[PyTree, optax.OptState]:
        """TrainModule: 2 * n_rows / batch_size Adam steps (at least 1; `n_minibatches` for a full window) on the
        mean Huber loss of minibatches drawn by `sample(key)`. A scan of static length with the extra steps of a
        partial window masked out."""
        n_steps = jnp.maximum(1, 2 * n_rows // self.cfg.batch_size)

        def batch_loss(p, batch):
            return jnp.mean(self.loss(p, *batch, hp))

        def step(carry, x):
            (p, o), (i, k) = carry, x
            grad = jax.grad(batch_loss)(p, sample(k))
            direction, o_new = self.tx.update(grad, o, p)
            p_new = jax.tree_util.tree_map(lambda a, u: a - hp.lr * u, p, direction)
            return _select(i < n_steps, (p_new, o_new), (p, o)), None

        xs = (jnp.arange(self.n_minibatches), jax.random.split(key, self.n_minibatches))
        (params, opt), _ = jax.lax.scan(step, (params, opt), xs)
        return params, opt

    def _train_candidate(self, state: DetectorState, spawn: Array, cand: Array, p0: PyTree, sample, key: Array):
        """If `spawn`: train `p0` (with a fresh Adam state o0) on `sample` into slot `cand` (else the slot keeps its
        values). Returns (params, opt_state) with the slot set, o0 and the slot's (params, opt_state)."""
        o0 = self.tx.init(p0)
        pc, oc = jax.lax.cond(
            spawn,
            lambda: self._train(p0, o0, sample, key, state.window.count, state.hp),
            lambda: (_slot(state.params, cand), _slot(state.opt_state, cand)),
        )
        return _set_slot(state.params, cand, pc), _set_slot(state.opt_state, cand, oc), o0, (pc, oc)

    def _sample_window(self, w: Window, key: Array):
        idx = jax.random.randint(key, (self.cfg.batch_size,), 0, jnp.maximum(w.count, 1))
        return w.obs[idx], w.action[idx], w.next_obs[idx]

    # --- per window (Alg 4.1 lines 17-32) -----------------------------------------------------------
    def update(self, state: DetectorState, key: Array) -> DetectorState:
        """The window step on the rows collected so far: normally a full window, but a partial one works too
        (TrainModule then takes 2 * rows / batch_size minibatches); an empty window changes nothing.

        Windows are assumed to see one mode (thesis 4.2.2). One that straddles a mode change favours a
        candidate fitted to the mixture (for sign-flipped modes, the half-way model beats both specialists),
        which can spawn a spurious module when the number of modes is unknown. Since modes only change
        between episodes, a caller can call `update` at episode ends to keep windows inside one episode."""
        return jax.lax.cond(state.window.count > 0, self._update, lambda s, k: s, state, key)

    def maybe_update(self, state: DetectorState, key: Array) -> DetectorState:
        return jax.lax.cond(self.window_full(state), self._update, lambda s, k: s, state, key)

    def _update(self, state: DetectorState, key: Array) -> DetectorState:
        if self.cfg.spawn_test == "action":  # beyond the thesis: the action-response test
            from cohac_jax import detector_action

            return detector_action.update(self, state, key)
        cfg, M, hp = self.cfg, self.cfg.max_modules, state.hp
        k_cand, k_active = jax.random.split(key)
        w = state.window
        rows = jnp.arange(cfg.window) < w.count
        sample_window = lambda k: self._sample_window(w, k)

        # 1. a candidate in the first free slot, trained from its initial values on the window (line 17)
        warm = state.n_windows < hp.warmup_windows
        spawn = (~warm) & (jnp.sum(state.live) < cfg.spawn_cap)
        cand = jnp.argmin(state.live).astype(jnp.int32)  # first non-live slot (0 if none: then spawn is False)
        is_cand = (jnp.arange(M) == cand) & spawn
        p0 = _slot(state.init_params, cand)
        params, opt_state, o0, (pc, oc) = self._train_candidate(state, spawn, cand, p0, sample_window, k_cand)

        # 2. live modules and candidate scored on the window's mean losses; switch rule (lines 18-26)
        losses = self.module_losses(params, w.obs, w.action, w.next_obs, hp)  # (M, n)
        mean_loss = jnp.sum(jnp.where(rows, losses, 0.0), axis=1) / jnp.maximum(w.count, 1)
        part = state.live | is_cand
        score = self.scores(mean_loss, part, hp)
        lam = jnp.where(part, state.lam + hp.window_alpha * (score - state.lam), 0.0)
        active = self._switch(lam, part, state.active, hp.phi)

        # 3. the candidate goes live if it became active, else back to its initial values (lines 27-31)
        adopted = spawn & (active == cand)
        reject = spawn & ~adopted
        live = state.live | (is_cand & adopted)
        params = _set_slot(params, cand, _select(reject, p0, pc))
        opt_state = _set_slot(opt_state, cand, _select(reject, o0, oc))
        lam = jnp.where(live, lam, 0.0)
        lam = lam / jnp.sum(lam)

        # 4. the active module trains on the window, or on its ring that the window joins (line 32)
        buffer = state.buffer
        if cfg.persistent_buffer:
            window_rows = dict(obs=w.obs, action=w.action, next_obs=w.next_obs)
            buffer = replay.add(buffer, window_rows, rows, jnp.full((cfg.window,), active, jnp.int32))

            def sample(k):
                b = replay.sample(buffer, k, cfg.batch_size, active)
                return b["obs"], b["action"], b["next_obs"]
        else:
            sample = sample_window
        pa, oa = self._train(_slot(params, active), _slot(opt_state, active), sample, k_active, w.count, hp)

        return state.replace(
            params=_set_slot(params, active, pa),
            opt_state=_set_slot(opt_state, active, oa),
            live=live,
            active=active,
            lam=lam,
            window=w.replace(count=jnp.zeros((), jnp.int32)),
            buffer=buffer,
            n_windows=state.n_windows + 1,
            last_window_active=active,
            last_window_loss=mean_loss[active],
            last_window_losses=mean_loss,
            last_window_n_live=jnp.sum(live).astype(jnp.int32),
            last_window_spawned=adopted,
            loss_scale=jnp.sum(jnp.where(state.live, mean_loss, 0.0)) / jnp.sum(state.live),
        )
