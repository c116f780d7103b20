"""The action-response window test (`DetectorConfig.spawn_test = "action"`): beyond the thesis.

Why. The thesis's window step trains a fresh candidate on the window and keeps it if its in-sample loss beats the
active module's by a margin. A linear module fitted to one window's narrow state region beats the global module
even inside one mode (its systematic, state-dependent error is local and the candidate absorbs it), so the
candidate wins inside mode 0 (`docs/design.md`). That advantage is about the *state*; a mode (torque sign, mass)
is about how the *action* moves the state. So this test asks only the question a mode answers: does the window's
response to the action agree with module i's?

How. For every slot i, the residual e_i = s' - T_i(s, a) on the window is regressed locally on [1, s, a] (ridge
least squares). The [1, s] part absorbs module i's local state error whatever its size; the action block B_i
(d s' / d a the module misses here) estimates the local control-Jacobian mismatch. With G_i = module i's own
d T_i / d a (mean over the window), the window's local truth is G_i + B_i, and the mismatch is the symmetric
relative difference

    rho_i = ||B_i|| / (||G_i|| + ||G_i + B_i|| + f max_j ||G_j||)  in [0, 1]

(f = `action_gain_floor`, j over the live modules; Frobenius norms, over the obs rows `Detector.action_rows`:
`action_rows` if given, else the env's `action_response_rows`; all if empty): 0 when the module's action response
matches, 1 for a flipped torque sign (B = -2G), about 0.96 between the pendulum's masses 1 and 50 (0.66 with the
default floor while a 0.1 kg module is live), 0.6 between pole lengths 0.5 and 1.0. The floor: a 50 kg pendulum's
gain is 1/50 of the 1 kg one's and smaller than Adam's step on the module's action weights, so its module's own G is
noise-sized, and without the floor its rho on its own windows swings between 0 and 1. The pendulum's masses need its
thdot row only (its `action_response_rows`, with the defaults `action_rho = 0.5`, `action_gain_floor = 0.05`): a
linear module's action coefficients in the cos / sin rows are artifacts of the state nonlinearity under a
state-dependent policy and swamp a 50 kg pendulum's response (docs/design.md).
Module i "explains" the window when rho_i < `action_rho`. Steps with
little action variation give no evidence: the ridge shrinks B to 0 (rho to 0), so such windows never spawn; nor
does a window of fewer than `action_min_rows` rows (an episode's short tail), whose regression is noise.

Decision at the window step (after warm-up; the per-step softmax rule of the thesis is unchanged): if the active
module explains the window, nothing changes; else switch to the live module with the smallest rho if it explains
the window; else spawn (while fewer than the cap are live): the new module starts as a *copy of the active one*
(its state dynamics are right; only the action response is wrong) with a fresh Adam state; a linear module's
action rows take the window's estimated response G + B at once (a step Adam's bounded steps may need many windows
for; a flipped B of size 1 at lr 3e-3 needs ~8), then it trains on the window,
becomes active; when no slot is free, switch to the smallest rho. Then the active module trains on the window,
as in the thesis. The fields are static (no new state): checkpoints of existing runs restore unchanged; a population
that varies them carries them per run as data (`WindowTest`, `Detector.mixed_test`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from cohac_jax.detector.slots import set_slot, slot

if TYPE_CHECKING:
    from cohac_jax.detector.config import WindowTest
    from cohac_jax.detector.tracker import Detector, DetectorState

Array = jax.Array
RIDGE = 1e-2  # ridge on each feature, relative to its mean square over the window: shrinks what barely varies


def control_mismatch(
    det: Detector,
    params,
    obs: Array,
    action: Array,
    next_obs: Array,
    rows: Array,
    live: Array | None = None,
    test: WindowTest | None = None,
):
    """rho_i (module docstring; on the obs rows `det.action_rows`, all if empty) of every slot on the window rows
    `rows`, shape (max_modules,), and each slot's action block B_i (all obs rows), shape (max_modules, action_dim,
    obs_dim). `live` (the live slots) sets the gain floor's scale (`action_gain_floor`; all slots if None). `test`
    (a mixed population's run): its row mask and gain floor instead of the config's."""
    n = jnp.maximum(jnp.sum(rows), 1).astype(obs.dtype)
    m = rows.astype(obs.dtype)[:, None]
    X = jnp.concatenate([jnp.ones((obs.shape[0], 1), obs.dtype), obs, action], axis=1) * m  # (n, p)
    mean = jnp.sum(X, 0) / n
    Xc = (X - mean) * m  # centred: the ridge then never shrinks the intercept
    lam = RIDGE * n * (jnp.sum(Xc * Xc, 0) / n + 1e-8)
    A = Xc.T @ Xc + jnp.diag(lam)
    ad = action.shape[1]
    rows_read = list(det.action_rows)  # `action_rows`, else the env's rows

    def one(p):
        pred = det.predict(p, obs, action)
        e = (next_obs - pred) * m
        ec = (e - jnp.sum(e, 0) / n) * m
        beta = jnp.linalg.solve(A, Xc.T @ ec)  # (p, d)
        B = beta[-ad:]  # (ad, d): the action block
        jac = jax.vmap(jax.jacfwd(lambda a, o: det.predict(p, o, a)), in_axes=(0, 0))(action, obs)  # (n, d, ad)
        G = jnp.sum(jnp.swapaxes(jac, 1, 2) * m[:, :, None], 0) / n  # (ad, d)
        if test is not None:  # a run's rows as a mask: zeros add nothing to the norms
            Br, Gr = B * test.rows, G * test.rows
        else:  # `action_rows`: the rows rho reads
            Br, Gr = (B, G) if not rows_read else (B[:, rows_read], G[:, rows_read])
        return jnp.stack([jnp.linalg.norm(Br), jnp.linalg.norm(Gr), jnp.linalg.norm(Gr + Br)]), B

    norms, B = jax.vmap(one)(params)
    b, g, gb = norms[:, 0], norms[:, 1], norms[:, 2]
    # a gain below what the module's training resolves (a 50 kg pendulum's) makes the ratio noise: floor the
    # denominator at a fraction of the largest live module's gain
    f = det.cfg.action_gain_floor if test is None else test.gain_floor
    floor = f * jnp.max(jnp.where(True if live is None else live, g, 0.0))
    return b / (g + gb + floor + 1e-12), B


def run_test(state: DetectorState) -> WindowTest | None:
    """A mixed population's run's own window test (`MixedDetectorState.test`); None: the config's."""
    return getattr(state, "test", None)


def _verdict(det: Detector, state: DetectorState, rho: Array) -> tuple[Array, Array, Array]:
    """Whether the window gets a verdict (after warm-up, at least `action_min_rows` rows: a full window always),
    the live slot with the smallest rho, and which slots explain the window."""
    cfg, w, t = det.cfg, state.window, run_test(state)
    min_rows, rho_max = (min(cfg.action_min_rows, cfg.window), cfg.action_rho) if t is None else (t.min_rows, t.rho)
    tested = (state.n_windows >= state.hp.warmup_windows) & (w.count >= min_rows)
    best = jnp.argmin(jnp.where(state.live, rho, jnp.inf)).astype(jnp.int32)
    return tested, best, rho < rho_max


def update(det: Detector, state: DetectorState, key: Array) -> DetectorState:
    """The window step of `spawn_test = "action"` (module docstring); `Detector._update`'s contract."""
    cfg, M, hp = det.cfg, det.cfg.max_modules, state.hp
    k_cand, k_active = jax.random.split(key)
    w = state.window
    rows = jnp.arange(cfg.window) < w.count
    sample = lambda k: det._sample_window(w, k)

    rho, B = control_mismatch(det, state.params, w.obs, w.action, w.next_obs, rows, state.live, run_test(state))
    live, active = state.live, state.active
    tested, best, explained = _verdict(det, state, rho)
    wrong = tested & ~explained[active]
    spawn = wrong & ~explained[best] & (jnp.sum(live) < cfg.spawn_cap)
    cand = jnp.argmin(live).astype(jnp.int32)  # first free slot (0 if none: then spawn is False)
    new_active = jnp.where(spawn, cand, jnp.where(wrong, best, active))

    p0 = slot(state.params, active)  # the copy of the active module
    if not cfg.hidden:  # linear: its action rows take the window's action response at once (G + B), then train
        od = det.obs_dim
        p0 = jax.tree_util.tree_map(lambda x: x.at[od:].add(B[active]) if x.ndim == 2 else x, p0)
    params, opt_state, _, _ = det._train_candidate(state, spawn, cand, p0, sample, k_cand)
    live = live | ((jnp.arange(M) == cand) & spawn)
    # the window's verdict replaces lambda (window_alpha = 1 in the thesis's reading): one-hot on the active module
    lam = jnp.where(new_active != active, (jnp.arange(M) == new_active).astype(jnp.float32), state.lam)
    lam = jnp.where(live, lam, 0.0)
    lam = lam / jnp.sum(lam)

    pa, oa = det._train(slot(params, new_active), slot(opt_state, new_active), sample, k_active, w.count, hp)
    losses = det.module_losses(params, w.obs, w.action, w.next_obs, hp)
    mean_loss = jnp.sum(jnp.where(rows, losses, 0.0), axis=1) / jnp.maximum(w.count, 1)
    return state.replace(
        params=set_slot(params, new_active, pa),
        opt_state=set_slot(opt_state, new_active, oa),
        live=live,
        active=new_active,
        lam=lam,
        window=w.replace(count=jnp.zeros((), jnp.int32)),
        n_windows=state.n_windows + 1,
        last_window_active=new_active,
        last_window_loss=mean_loss[new_active],
        last_window_losses=mean_loss,
        last_window_n_live=jnp.sum(live).astype(jnp.int32),
        last_window_spawned=spawn,
        loss_scale=jnp.sum(jnp.where(state.live, mean_loss, 0.0)) / jnp.sum(state.live),
    )


def judge(det: Detector, state: DetectorState) -> DetectorState:
    """The window step of a test episode (nothing learns): the action test's verdict moves the active module to
    the live one with the smallest rho when the active one does not explain the window and that one does; no spawn,
    no training; the window empties. Why: in a test phase the per-step softmax rule alone is all that could
    switch, and between masses (a 50 kg module acting in the 1 kg mode) it never does."""
    cfg = det.cfg
    w = state.window
    rows = jnp.arange(cfg.window) < w.count
    rho, _ = control_mismatch(det, state.params, w.obs, w.action, w.next_obs, rows, state.live, run_test(state))
    tested, best, explained = _verdict(det, state, rho)
    switch = tested & ~explained[state.active] & explained[best]
    one_hot = (jnp.arange(cfg.max_modules) == best).astype(jnp.float32)
    return state.replace(
        active=jnp.where(switch, best, state.active),
        lam=jnp.where(switch, one_hot, state.lam),
        window=w.replace(count=jnp.zeros((), jnp.int32)),
    )
