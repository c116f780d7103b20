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
                  never calls `update`; it calls `observe(..., record=False)`, which scores and switches only, or
                  (the action test: `judges_in_tests`) records the window and closes it with `judge`.
  `maybe_update`  `update` when the window is full, else nothing.

Everything is jittable and vmappable: a batch of runs is `jax.vmap` of these functions over states, keys and
transitions. Loops are `lax.scan`s, data-dependent branches are `lax.cond`/`where`, shapes are static.

The config (`DetectorConfig`, the traced `DetectorHyper` and `HYPER_FIELDS`) is in `detector.config`.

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
from cohac_jax.config import _fail
from cohac_jax.detector import action as detector_action
from cohac_jax.detector.config import DetectorConfig, DetectorHyper, WindowTest
from cohac_jax.detector.slots import select, set_slot, slot
from cohac_jax.networks import MLP

Array = jax.Array
PyTree = Any


# ----------------------------------------------------------------------------------------------
# State
# ----------------------------------------------------------------------------------------------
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


@struct.dataclass
class MixedDetectorState(DetectorState):
    """The state of a detector whose window test is per-run data (`Detector.mixed_test`). A subclass, not a field of
    `DetectorState`: a checkpoint restores only into the tree structure it was written from (orbax compares them,
    None nodes included), so every other run's state keeps the structure of the checkpoints already written."""

    test: WindowTest = None  # type: ignore[assignment]  # this run's window test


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
    # The env's obs rows that respond to its actions within a step (`Env.action_response_rows`; () = every row): what
    # the action test reads unless `cfg.action_rows` is given. Static: part of the compiled program, not the state.
    env_rows: tuple[int, ...] = ()
    # The window test and its companions (`detector.config.TEST_FIELDS`) per run, in `MixedDetectorState.test`, not in
    # `cfg`: a population that varies them (the thesis's test beside the action test) then is one program. Both tests
    # run at every window step and each run keeps its own; a single config leaves this off and compiles one.
    mixed_test: bool = False

    def __post_init__(self) -> None:
        for name, rows in (("action_rows", self.action_rows), ("env_rows", self.env_rows)):
            if rows and max(rows) >= self.obs_dim:
                _fail("DetectorConfig", name, rows, f"obs rows below obs_dim = {self.obs_dim}")

    @property
    def action_rows(self) -> tuple[int, ...]:
        """The obs rows the action test reads (() = every row): `cfg.action_rows` if given, else the env's."""
        rows = self.cfg.action_rows
        return self.env_rows if rows == "env" else rows  # type: ignore[return-value]

    @property
    def net(self) -> MLP:
        return MLP(self.cfg.hidden, self.obs_dim)

    # --- what HAC's episode loop needs (the `hac.acting.Tracker` protocol) ----------------------------------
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
        mixed = dict(test=WindowTest.of(cfg, self.env_rows, self.obs_dim)) if self.mixed_test else {}
        return (MixedDetectorState if self.mixed_test else DetectorState)(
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
            **mixed,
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
        """`hac.acting.collect` then closes a pending window after every training episode (`window_pending`)."""
        return self.mixed_test or self.cfg.close_at_episode_end

    def window_pending(self, state: DetectorState) -> Array:
        pending = state.window.count > 0
        return pending & state.test.close if self.mixed_test else pending

    @property
    def judges_in_tests(self) -> bool:
        """`hac.acting.collect` then fills the window in test episodes too (where `records_in_tests`) and closes it
        with `judge`."""
        return self.mixed_test or self.cfg.test == "action"

    def records_in_tests(self, state: DetectorState) -> Array | bool:
        """Whether a test episode fills this run's window (the action test's runs of a mixed population only)."""
        return state.test.action if self.mixed_test else True

    def judge(self, state: DetectorState) -> DetectorState:
        """The window step of a test episode: switch only, nothing learns (`detector.action.judge`)."""
        judged = detector_action.judge(self, state)
        if not self.mixed_test:
            return judged
        return jax.tree_util.tree_map(lambda j, s: jnp.where(state.test.action, j, s), judged, state)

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
            return select(i < n_steps, (p_new, o_new), (p, o)), None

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
            lambda: (slot(state.params, cand), slot(state.opt_state, cand)),
        )
        return set_slot(state.params, cand, pc), set_slot(state.opt_state, cand, oc), o0, (pc, oc)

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
        if self.mixed_test:  # each run's own test (under vmap both run, and each run keeps its own)
            action = lambda s, k: detector_action.update(self, s, k)
            return jax.lax.cond(state.test.action, action, self._thesis_update, state, key)
        if self.cfg.test == "action":  # beyond the thesis: the action-response test ("auto" resolved)
            return detector_action.update(self, state, key)
        return self._thesis_update(state, key)

    def _thesis_update(self, state: DetectorState, key: Array) -> DetectorState:
        """The thesis's window step (Alg 4.1 lines 17-32)."""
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
        p0 = slot(state.init_params, cand)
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
        params = set_slot(params, cand, select(reject, p0, pc))
        opt_state = set_slot(opt_state, cand, select(reject, o0, oc))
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
        pa, oa = self._train(slot(params, active), slot(opt_state, active), sample, k_active, w.count, hp)

        return state.replace(
            params=set_slot(params, active, pa),
            opt_state=set_slot(opt_state, active, oa),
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
