"""Check SPEC section 2's pendulum physics note with a hand-made controller.

The controller is energy shaping (pump the pendulum's energy towards the energy of the upright rest state
with the largest power the torque limit allows) plus a gravity-compensated PD law near the top, torque
clipped to [-2, 2]. It knows the mode's physical parameters: it is a check of what is physically
reachable within the episode's action budget, not an agent. An episode succeeds when HAC's end-goal test
`within(project_end_goal(obs), [0, 0], end_goal_thresholds)` holds after any action.

Reported per mass: the success rate on `--n-starts` start states drawn with `env.reset` (seeded), and on a
deterministic grid of `--n-grid` start angles spanning [pi/4, 7pi/4] with thdot = 0 (the expected rate
without sampling noise). `--bound` also runs a gradient-based open-loop trajectory optimisation (Adam on
all 1000 torques, started from the controller's own actions) from the 50 kg grid starts near the edge of
the controller's success region, as a check that a better controller could not do much better.

    python experiments/pendulum_physics_check.py --n-starts 200 --seed 0 --bound

writes docs/results/pendulum_physics_check.json.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import shlex
import sys
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cohac_jax.envs.base import mode_params, within
from cohac_jax.envs.pendulum import Pendulum, PendulumParams, PendulumState, wrap_angle

ACTION_DT = Pendulum.dt * Pendulum.substeps  # 0.02 s per action
RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "docs", "results")
RESULTS = os.path.normpath(os.path.join(RESULTS, "pendulum_physics_check.json"))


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


def _write_json(path: str, data: dict) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2)
        f.write("\n")
    os.replace(tmp, path)


def _device() -> str:
    dev = jax.devices()[0]
    if dev.platform == "cpu":
        name = platform.processor() or platform.machine()
        try:
            with open("/proc/cpuinfo") as f:
                name = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), name)
        except OSError:
            pass
        return f"cpu: {name} ({os.cpu_count()} cores)"
    return f"{dev.platform}: {dev.device_kind}"


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n-starts", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n-grid", type=int, default=1000, help="deterministic start angles (0 to skip)")
    p.add_argument("--bound", action="store_true", help="also run the 50 kg open-loop optimisation check")
    p.add_argument("--out", default=RESULTS)
    args = p.parse_args(argv)
    t0 = time.time()
    env = Pendulum()
    res = check(env, args.n_starts, args.seed, args.n_grid)
    print(f"{args.n_starts} starts (seed {args.seed}), at most {env.max_actions} actions:")
    for mass, r in res.items():
        steps = r["mean_steps_to_success"]
        print(
            f"  mass {mass:>4} kg: {r['successes']}/{args.n_starts} ({100 * r['rate']:.1f}%)"
            + (f", mean steps to success {steps:.1f}" if steps is not None else "")
            + (f"; grid {r['grid_successes']}/{args.n_grid} ({100 * r['grid_rate']:.1f}%)" if args.n_grid else "")
        )
    data = {
        "n_starts": args.n_starts,
        "seed": args.seed,
        "max_actions": env.max_actions,
        "success": {m: r["rate"] for m, r in res.items()},
        "successes": {m: r["successes"] for m, r in res.items()},
        "mean_steps_to_success": {m: r["mean_steps_to_success"] for m, r in res.items()},
        "n_grid": args.n_grid,
        "grid_success": {m: r["grid_rate"] for m, r in res.items()} if args.n_grid else None,
        "three_mode_mean_success": float(np.mean([r["rate"] for r in res.values()])),
        "gains": {f"{m:g}": g._asdict() for m, g in GAINS.items()},
    }
    masses = [float(m) for m in env.mode_table("mass").mass]
    heavy_mode = int(np.argmax(masses))
    heavy = f"{masses[heavy_mode]:g}"
    if args.n_grid:
        theta = np.asarray(wrap_angle(grid_starts(args.n_grid).theta))
        ok = res[heavy]["grid_ok"]
        edge = np.abs(theta[ok]).max() if ok.any() else np.pi / 4
        data["grid_max_abs_theta0_success"] = {heavy: float(edge)}
        params = mode_params(env.mode_table("mass"), heavy_mode)
        mgl = float(params.mass * params.gravity * params.length)
        e_need = mgl * (np.cos(env.end_goal_thresholds[0]) - 1.0)
        e_max = np.asarray(pumped_energy(env, params, grid_starts(args.n_grid)))
        data["energy_check"] = {
            "mass": heavy,
            "energy_needed_J": e_need,
            "grid_rate_reaching_it": float((e_max >= e_need).mean()),
            "grid_rate_within_1J_of_it": float((e_max >= e_need - 1.0).mean()),
        }
        ec = data["energy_check"]
        print(
            f"  {heavy} kg energy check: bang-bang pumping reaches the {e_need:.2f} J the goal region needs"
            f" from {100 * ec['grid_rate_reaching_it']:.1f}% of grid starts"
            f" ({100 * ec['grid_rate_within_1J_of_it']:.1f}% within 1 J of it)"
        )
        if args.bound:
            near = np.abs(np.abs(theta) - edge) <= 0.1
            found = open_loop_check(env, heavy_mode, theta[near])
            extra = int((found & ~ok[near]).sum())
            lost = int((~found & ok[near]).sum())
            data["open_loop_check"] = {
                "mass": heavy,
                "starts_checked": int(near.sum()),
                "abs_theta0_range": [float(np.abs(theta[near]).min()), float(np.abs(theta[near]).max())],
                "controller_successes": int(ok[near].sum()),
                "optimised_successes": int(found.sum()),
                "extra_over_controller": extra,
                "grid_rate_best_found": float((ok.sum() + extra) / args.n_grid),
            }
            print(
                f"  open-loop optimisation from {int(near.sum())} {heavy} kg grid starts with |th0|"
                f" within 0.1 of the controller's edge {edge:.4f}: {int(found.sum())} succeed (controller"
                f" {int(ok[near].sum())}, {extra} extra, {lost} lost); best grid rate found"
                f" {100 * data['open_loop_check']['grid_rate_best_found']:.1f}%"
            )
    argv_used = sys.argv[1:] if argv is None else argv
    script = os.path.relpath(os.path.abspath(__file__), os.path.join(os.path.dirname(RESULTS), "..", ".."))
    data["command"] = " ".join(["python", script] + [shlex.quote(a) for a in argv_used])
    data["device"] = _device()
    data["wall_s"] = round(time.time() - t0, 1)
    _write_json(args.out, data)
    print(f"wrote {args.out}")
    return data


if __name__ == "__main__":
    main()
