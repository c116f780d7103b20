"""The ant reacher's detector-benchmark streams, rolled out with MuJoCo's C engine (`detector_bench`).

Why C. MJX rollouts on a 2-core CPU cost minutes per thousand episodes' worth of steps; `mujoco.mj_step` on the
same model (`ant_reacher.build_mj_model`: the MJCF the MJX env puts on the device) costs a few ms per action
(15 RK4 steps). The physics are the env's: each mode's model is `edit_model` of the base model with the mode's
mass / friction / gravity (unchanged for the named sets), and the action is clipped to [-1, 1] and multiplied by
the mode's per-motor sign (`AntReacher.build_mode_table`), as `AntReacher.step` does. MJX's one known difference
(the friction pyramid's tangent frame, `tests/test_ant.py`) is not the detector's concern: the stream is a real
MuJoCo ant either way.

Episodes follow `AntReacher.reset` (start x, y ~ U[-9.5, 9.5] at least 8 m from the goal, the HAC start pose, zero
velocity) and end at the budget or when the torso is within the end-goal thresholds. Random numbers come from
numpy (seeded per stream seed), not JAX: the streams are the same on every machine with the same MuJoCo.

Policies: `random` only (uniform actions in [-1, 1]^8). There is no scripted ant controller (a competent one is a
locomotion controller, not a few lines) and no trained ant policy yet.
"""

from __future__ import annotations

import mujoco
import numpy as np

from cohac_jax.envs.ant_reacher import (
    INIT_JOINTS,
    INIT_QUAT,
    INIT_Z,
    MIN_START_GOAL_DIST,
    MODEL_PARAMS,
    N_QVEL,
    START_RANGE,
    AntReacher,
    edit_model,
)
from cohac_jax.envs.mode_table import PARAMS


def mode_models(env: AntReacher, modes: str) -> list[tuple[mujoco.MjModel, np.ndarray]]:
    """(MuJoCo model, per-motor action sign) of every mode of the named set `modes`."""
    table = env.table_of(modes)
    signs = np.asarray(env.build_mode_table(table).action_sign, np.float64)
    defaults = tuple(PARAMS["ant_reacher"][k].default for k in MODEL_PARAMS)
    out = []
    for i, values in enumerate(zip(*(table.column(k) for k in MODEL_PARAMS), strict=True)):
        model = env.mj_model if values == defaults else edit_model(env.mj_model, *values)
        out.append((model, signs[i]))
    return out


def rollouts(env: AntReacher, modes: str, episode_modes: np.ndarray, seed: int) -> dict[str, np.ndarray]:
    """One seed's random-policy episodes, flat: obs, action, next_obs, end, mode (valid steps only)."""
    rng = np.random.default_rng(seed)
    models = mode_models(env, modes)
    datas = [mujoco.MjData(m) for m, _ in models]
    g_lo, g_hi = np.asarray(env.end_goal_space.low), np.asarray(env.end_goal_space.high)
    a_lo, a_hi = np.asarray(env.action_space.low), np.asarray(env.action_space.high)
    thr = np.asarray(env.end_goal_thresholds)
    obs, act, nxt, end, mode = [], [], [], [], []
    for m in episode_modes:
        model, sign = models[int(m)]
        d = datas[int(m)]
        goal = rng.uniform(g_lo, g_hi)
        xy = rng.uniform(-START_RANGE, START_RANGE, 2)
        while np.sum((xy - goal[:2]) ** 2) <= MIN_START_GOAL_DIST**2:
            xy = rng.uniform(-START_RANGE, START_RANGE, 2)
        mujoco.mj_resetData(model, d)
        d.qpos[:] = np.r_[xy, INIT_Z, INIT_QUAT, INIT_JOINTS]
        d.qvel[:] = np.zeros(N_QVEL)
        mujoco.mj_forward(model, d)
        o = np.r_[d.qpos, d.qvel].astype(np.float32)
        for t in range(env.max_actions):
            a = rng.uniform(a_lo, a_hi).astype(np.float32)
            d.ctrl[:] = sign * np.clip(a, -1.0, 1.0)
            for _ in range(env.frame_skip):
                mujoco.mj_step(model, d)
            o2 = np.r_[d.qpos, d.qvel].astype(np.float32)
            hit = bool(np.all(np.abs(o2[:3] - goal) <= thr))
            obs.append(o), act.append(a), nxt.append(o2), mode.append(int(m))
            end.append(hit or t == env.max_actions - 1)
            o = o2
            if hit:
                break
    return dict(
        obs=np.stack(obs),
        action=np.stack(act),
        next_obs=np.stack(nxt),
        end=np.asarray(end),
        mode=np.asarray(mode, np.int32),
    )
