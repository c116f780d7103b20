"""A hand-made pendulum controller that knows each mode's physics: what is reachable within the episode's action
budget (SPEC section 2's physics note), and the energy and open-loop checks around it.

The controller is energy shaping (pump the pendulum's energy towards the energy of the upright rest state with the
largest power the torque limit allows) plus a gravity-compensated PD law near the top, torque clipped to [-2, 2]. It is
a check of what is physically reachable, not an agent. An episode succeeds when HAC's end-goal test
`within(project_end_goal(obs), [0, 0], end_goal_thresholds)` holds after any action. `experiments/
pendulum_physics_check.py` runs it and writes docs/results/pendulum_physics_check.json.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cohac_jax.envs.base import mode_params, within
from cohac_jax.envs.pendulum import Pendulum, PendulumParams, PendulumState

ACTION_DT = Pendulum.dt * Pendulum.substeps  # 0.02 s per action


class Gains(NamedTuple):
    k_energy: float  # energy-shaping gain, 1 / (J rad/s): u = -k (E - E*) thdot (+ damping compensation)
    e_target: float  # target energy E*, as a fraction of m g l (0 = upright at rest)
    pd_angle: float  # |theta| below which the PD law takes over (rad)
    pd_omega: float  # PD natural frequency (rad/s)
    pd_zeta: float  # PD damping ratio


# Tuned per mass (the 50 kg rate is flat in k_energy from 0.5 to 100 and in e_target from -0.01 to 0.005;
# the goal region needs E >= m g l (cos 0.16581 - 1) = -3.36 J there). For 50 kg E* sits a little below
# the upright energy, so the pendulum coasts to rest just short of the top, inside the goal region, instead
# of crawling along the homoclinic orbit; its PD law cannot hold anything (gravity torque at 9.5 deg is
# 40 N m against 2 N m of motor).
GAINS = {
    0.1: Gains(k_energy=50.0, e_target=0.0, pd_angle=1.0, pd_omega=10.0, pd_zeta=0.8),
    1.0: Gains(k_energy=5.0, e_target=0.0, pd_angle=0.5, pd_omega=10.0, pd_zeta=0.8),
    50.0: Gains(k_energy=2.0, e_target=-0.004, pd_angle=0.05, pd_omega=2.0, pd_zeta=0.8),
}


def gains_for(mass: float) -> Gains:
    return GAINS[min(GAINS, key=lambda m: abs(m - mass))]


def energy(params: PendulumParams, theta: jax.Array, theta_dot: jax.Array) -> jax.Array:
    """Mechanical energy relative to the upright rest state (theta = 0 is upright)."""
    inertia = params.mass * params.length**2
    mgl = params.mass * params.gravity * params.length
    return 0.5 * inertia * theta_dot**2 + mgl * (jnp.cos(theta) - 1.0)


def controller(params: PendulumParams, gains: Gains, obs: jax.Array) -> jax.Array:
    """Energy shaping swing-up + PD near the top; returns a (1,) action in [-2, 2]."""
    th = jnp.arctan2(obs[1], obs[0])
    w = obs[2]
    inertia = params.mass * params.length**2
    mgl = params.mass * params.gravity * params.length
    # dE/dt = u thdot - b thdot^2: drive E to E* (saturates to bang-bang u = 2 sign(thdot) far from it).
    # The action is held for 0.02 s: pump with the velocity predicted for the middle of that period, so
    # the torque's sign matches the direction the pendulum moves over most of it.
    w_mid = w + 0.5 * ACTION_DT * (mgl * jnp.sin(th) - params.damping * w) / inertia
    e_err = energy(params, th, w) - gains.e_target * mgl
    u_swing = -gains.k_energy * e_err * w_mid + params.damping * w_mid
    # gravity-compensated PD around the top
    kp = inertia * gains.pd_omega**2
    kd = 2.0 * inertia * gains.pd_zeta * gains.pd_omega
    u_pd = -mgl * jnp.sin(th) - kp * th - (kd - params.damping) * w
    u = jnp.where(jnp.abs(th) < gains.pd_angle, u_pd, u_swing)
    # the env applies torque_sign * action: undo it so the controller's u is the physical torque
    return jnp.clip(u * params.torque_sign, -2.0, 2.0)[None]


def episode(env: Pendulum, params: PendulumParams, gains: Gains, state0: PendulumState):
    """One controlled episode: (success, actions until the first success, or max_actions)."""
    goal = jnp.zeros((2,), jnp.float32)
    thresholds = jnp.asarray(env.end_goal_thresholds, jnp.float32)

    def body(carry, t):
        state, first = carry
        state = env.step(params, state, controller(params, gains, env.observe(state)))
        hit = within(env.project_end_goal(env.observe(state)), goal, thresholds)
        return (state, jnp.where((first < 0) & hit, t + 1, first)), None

    (_, first), _ = jax.lax.scan(body, (state0, jnp.int32(-1)), jnp.arange(env.max_actions))
    return first >= 0, jnp.where(first >= 0, first, env.max_actions)


@functools.partial(jax.jit, static_argnums=0)
def episodes(env: Pendulum, params: PendulumParams, gains: Gains, states: PendulumState):
    """`episode` vmapped over a batch of start states; params and gains are traced (one compile)."""
    gains = Gains(*(jnp.float32(g) for g in gains))
    return jax.vmap(lambda s: episode(env, params, gains, s))(states)


def sampled_starts(env: Pendulum, n: int, seed: int) -> PendulumState:
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    return jax.vmap(lambda k: env.reset(None, k))(keys)


def grid_starts(n: int) -> PendulumState:
    """n start angles at the midpoints of n equal cells of [pi/4, 7pi/4], at rest."""
    theta = np.pi / 4 + (np.arange(n) + 0.5) * (1.5 * np.pi / max(n, 1))
    return PendulumState(jnp.asarray(theta, jnp.float32), jnp.zeros((n,), jnp.float32))


def concat(a: PendulumState, b: PendulumState) -> PendulumState:
    return jax.tree_util.tree_map(lambda x, y: jnp.concatenate([x, y]), a, b)


def check(env: Pendulum, n_starts: int, seed: int, n_grid: int) -> dict:
    """Per mass of the 'mass' mode set: successes on the sampled starts and on the angle grid."""
    table = env.mode_table("mass")
    states = concat(sampled_starts(env, n_starts, seed), grid_starts(n_grid))
    out = {}
    for mode in range(env.n_modes("mass")):
        params = mode_params(table, mode)
        mass = float(params.mass)
        ok, steps = (np.asarray(x) for x in episodes(env, params, gains_for(mass), states))
        s_ok, s_steps, g_ok = ok[:n_starts], steps[:n_starts], ok[n_starts:]
        out[f"{mass:g}"] = {
            "successes": int(s_ok.sum()),
            "rate": float(s_ok.mean()),
            "mean_steps_to_success": float(s_steps[s_ok].mean()) if s_ok.any() else None,
            "grid_successes": int(g_ok.sum()),
            "grid_rate": float(g_ok.mean()) if n_grid else None,
            "grid_ok": g_ok,
        }
    return out


def open_loop_check(env: Pendulum, mass_mode: int, theta0: np.ndarray, iters: int = 2000) -> np.ndarray:
    """Whether Adam on all max_actions torques (tanh-squashed into [-2, 2], started from the controller's
    actions) finds a sequence that enters the goal region from (theta0, 0); one bool per start."""
    import optax

    params = mode_params(env.mode_table("mass"), mass_mode)
    gains = Gains(*(jnp.float32(g) for g in gains_for(float(params.mass))))
    thr = jnp.asarray(env.end_goal_thresholds, jnp.float32)

    def dist(th0, us):  # per step: 0 inside the goal region, else scaled squared excess
        def body(s, u):
            s = env.step(params, s, u[None])
            g = env.project_end_goal(env.observe(s))
            return s, jnp.sum((jax.nn.relu(jnp.abs(g) - thr) / thr) ** 2)

        return jax.lax.scan(body, PendulumState(th0, jnp.float32(0.0)), us)[1]

    def controller_actions(th0):
        def body(s, _):
            u = controller(params, gains, env.observe(s))
            return env.step(params, s, u), u[0]

        return jax.lax.scan(body, PendulumState(th0, jnp.float32(0.0)), None, length=env.max_actions)[1]

    def optimise(th0):
        p = jnp.arctanh(jnp.clip(controller_actions(th0) / 2.0, -0.97, 0.97))
        loss = lambda p: -0.01 * jax.nn.logsumexp(-dist(th0, 2.0 * jnp.tanh(p)) / 0.01)  # soft min over t
        opt = optax.adam(0.03)

        def it(c, _):
            p, st, best = c
            g = jax.grad(loss)(p)
            upd, st = opt.update(g, st)
            p = optax.apply_updates(p, upd)
            return (p, st, jnp.minimum(best, dist(th0, 2.0 * jnp.tanh(p)).min())), None

        best0 = dist(th0, 2.0 * jnp.tanh(p)).min()
        (_, _, best), _ = jax.lax.scan(it, (p, opt.init(p), best0), None, length=iters)
        return best <= 0.0

    return np.asarray(jax.jit(jax.vmap(optimise))(jnp.asarray(theta0, jnp.float32)))


@functools.partial(jax.jit, static_argnums=0)
def pumped_energy(env: Pendulum, params: PendulumParams, states: PendulumState) -> jax.Array:
    """Largest energy (J, 0 = upright at rest) that bang-bang pumping u = 2 sign(thdot) reaches within
    max_actions, per start: maximum-power pumping, so (up to the small gain that perfect timing of the
    switches adds) no controller has more energy at any step. Entering the goal region needs
    E >= m g l (cos 0.16581 - 1), -3.36 J for 50 kg."""
    inertia = params.mass * params.length**2
    mgl = params.mass * params.gravity * params.length

    def one(s0):
        def body(s, _):
            w_mid = s.theta_dot + 0.5 * ACTION_DT * (mgl * jnp.sin(s.theta) - params.damping * s.theta_dot) / inertia
            s = env.step(params, s, jnp.where(w_mid >= 0, 2.0, -2.0)[None] * params.torque_sign)
            return s, energy(params, s.theta, s.theta_dot)

        return jax.lax.scan(body, s0, None, length=env.max_actions)[1].max()

    return jax.vmap(one)(states)
