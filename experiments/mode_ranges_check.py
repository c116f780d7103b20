"""Where the mode-table ranges come from: the physics at and beyond each allowed extreme (docs/envs.md).

    python experiments/mode_ranges_check.py [--episodes 8] [--actions 200] [--out docs/results/mode_ranges_check.json]

Ant: MuJoCo's C simulator on the edited model of each setting (`ant_reacher.edit_model`: the same edit the MJX
mode swap uses), random uniform actions from HAC's start pose, `--episodes` x `--actions` actions (15 physics
steps each). Reported: non-finite states, MuJoCo's warnings (bad qacc, solver and contact overflows), the largest
joint speed, and the fraction of time the torso stays above the floor (z > 0.2). Pendulum: the JAX env at its
length / gravity extremes with bang-bang torques, checking that the angular speed stays bounded (the
semi-implicit Euler step is stable while dt^2 g / l < 4).
"""

from __future__ import annotations

import argparse
import json
import time

import mujoco
import numpy as np

from cohac_jax.envs.ant_reacher import INIT_JOINTS, INIT_QUAT, INIT_Z, build_mj_model, edit_model

ANT_SETTINGS = [  # (mass_scale, friction, gravity): the defaults, each allowed extreme, and beyond
    (1.0, 1.0, 9.81),
    (0.25, 1.0, 9.81),
    (4.0, 1.0, 9.81),
    (1.0, 0.1, 9.81),
    (1.0, 5.0, 9.81),
    (1.0, 1.0, 0.0),
    (1.0, 1.0, 20.0),
    (0.25, 0.1, 20.0),
    (4.0, 5.0, 0.0),
    (0.25, 5.0, 20.0),
    (0.05, 1.0, 9.81),  # beyond the allowed [0.1, 10], [0.05, 5], [0, 30] from here on
    (20.0, 1.0, 9.81),
    (1.0, 0.01, 9.81),
    (1.0, 20.0, 9.81),
    (1.0, 1.0, 50.0),
]


def ant_setting(mass_scale: float, friction: float, gravity: float, episodes: int, actions: int, seed: int) -> dict:
    m = edit_model(build_mj_model(), mass_scale, friction, gravity)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(seed)
    bad, max_speed, upright, steps = 0, 0.0, 0, 0
    warnings = np.zeros(len(d.warning), np.int64)
    for _ in range(episodes):
        mujoco.mj_resetData(m, d)
        d.qpos[:] = np.concatenate([rng.uniform(-9.5, 9.5, 2), [INIT_Z], INIT_QUAT, INIT_JOINTS])
        for _ in range(actions):
            d.ctrl[:] = rng.uniform(-1.0, 1.0, m.nu)
            for _ in range(15):
                mujoco.mj_step(m, d)
            if not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()):
                bad += 1
                break
            max_speed = max(max_speed, float(np.abs(d.qvel[6:]).max()))
            upright += int(d.qpos[2] > 0.2)
            steps += 1
        warnings += np.array([w.number for w in d.warning])
    names = [mujoco.mjtWarning(i).name for i in range(len(warnings))]
    return {
        "mass_scale": mass_scale,
        "friction": friction,
        "gravity": gravity,
        "non_finite_episodes": bad,
        "warnings": {n: int(c) for n, c in zip(names, warnings, strict=True) if c},
        "max_joint_speed": round(max_speed, 2),
        "torso_above_0.2": round(upright / max(steps, 1), 3),
    }


def pendulum_extremes(actions: int) -> list[dict]:
    import jax
    import jax.numpy as jnp

    from cohac_jax.envs.pendulum import Pendulum, PendulumParams

    env, out = Pendulum(), []
    for length, gravity, mass in ((0.01, 100.0, 0.01), (0.01, 100.0, 1000.0), (10.0, 0.0, 0.01), (0.001, 100.0, 1.0)):
        # (0.001, 100): beyond the allowed length (built directly, not through the checked table)
        f = lambda v: jnp.asarray(v, jnp.float32)
        p = PendulumParams(mass=f(mass), length=f(length), damping=f(0.1), gravity=f(gravity), torque_sign=f(1.0))
        s, top = env.reset(p, jax.random.PRNGKey(0)), 0.0
        for k in range(actions):
            s = env.step(p, s, jnp.array([2.0 if (k // 25) % 2 else -2.0]))
            top = max(top, abs(float(s.theta_dot)))
        out.append(
            {
                "length": length,
                "gravity": gravity,
                "mass": mass,
                "max_abs_thdot": round(top, 2),
                "finite": bool(np.isfinite(top)),
                "dt2_g_over_l": round(0.002**2 * gravity / length, 4),
            }
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--actions", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--parts", default="ant,pendulum", help="comma-separated: ant, pendulum")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    t, parts = time.time(), a.parts.split(",")
    rows = [ant_setting(*s, a.episodes, a.actions, a.seed) for s in ANT_SETTINGS] if "ant" in parts else []
    for r in rows:
        print(json.dumps(r), flush=True)
    pend = pendulum_extremes(a.actions) if "pendulum" in parts else []
    for r in pend:
        print(json.dumps(r), flush=True)
    res = {
        "command": " ".join(
            [
                "experiments/mode_ranges_check.py",
                f"--episodes {a.episodes}",
                f"--actions {a.actions}",
                f"--seed {a.seed}",
            ]
        ),
        "ant": rows,
        "pendulum": pend,
        "wall_s": round(time.time() - t, 1),
    }
    if a.out:
        from cohac_jax.results import atomic_write_json

        atomic_write_json(a.out, res)


if __name__ == "__main__":
    main()
