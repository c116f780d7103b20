"""The ant reacher's detector-benchmark streams, rolled out with MuJoCo's C engine (`bench.streams`).

Why C. MJX rollouts on a 2-core CPU cost minutes per thousand episodes' worth of steps; `mujoco.mj_step` on the
same model (`ant_reacher.build_mj_model`: the MJCF the MJX env puts on the device) costs about 2 ms per action
(15 RK4 steps, idle CPU). The physics are the env's: each mode's model is `edit_model` of the base model with the
mode's mass / friction / gravity (unchanged for the named sets), and the action is clipped to [-1, 1] and
multiplied by the mode's per-motor sign (`AntReacher.build_mode_table`), as `AntReacher.step` does. MJX's one
known difference (the friction pyramid's tangent frame, `tests/test_ant.py`) is not the detector's concern: the
stream is a real MuJoCo ant either way.

Episodes follow `AntReacher.reset` (start x, y ~ U[-9.5, 9.5] at least 8 m from the goal, the HAC start pose, zero
velocity) and end at the budget or when the torso is within the end-goal thresholds. Random numbers come from
numpy (seeded per stream seed), not JAX: the streams are the same on every machine with the same MuJoCo.

Policies:
  random    uniform actions in [-1, 1]^8. They do not depend on the state, so an episode is one open-loop
            `mujoco.rollout` call (the physics in C without a Python step loop); the streams equal the
            step-by-step loop's bit for bit (`tests/test_ant_streams.py`), random draws included.
  scripted  `gait_action`: a trot (diagonal leg pairs half a period apart) whose hip sweeps push the torso
            toward the goal in the torso's frame, tracked by a P controller on the joint angles, with HAC's
            level-0 exploration (Gaussian noise 0.1 x half range; a uniform action with probability 0.2). The
            controller knows its mode, as the pendulum's script does and as a trained per-mode CoHAC actor
            would: its command is the mode's per-motor sign x the gait, so the motors receive the same torques
            and the ant reaches its goal in every mode (within a few hundred actions); the modes differ only
            in how the action moves the state, which is what the detector must see (an earlier
            mode-blind gait never ended a flipped-mode episode).
A trained ant policy (`trained`, `bench.streams`) is a results directory's checkpoint rolled out under MJX, such as
the CPU-size cohac run of the README (`cohac train --preset fig5_4-cpu --agent cohac --seeds 2 --out DIR`).
"""

from __future__ import annotations

import mujoco
import mujoco.rollout
import numpy as np

from cohac_jax.envs.ant_reacher import (
    INIT_JOINTS,
    INIT_QUAT,
    INIT_Z,
    MIN_START_GOAL_DIST,
    MODEL_PARAMS,
    N_QPOS,
    N_QVEL,
    START_RANGE,
    AntReacher,
    edit_model,
)
from cohac_jax.envs.mode_table import PARAMS

POLICIES = ("random", "scripted")

# The scripted gait (chosen on seeds 0-3 of `runs/gait_proto.py`, never on the benchmark's seeds 100-119).
GAIT_PERIOD = 4  # actions per gait cycle (1.2 s): periods 6 and 8 travelled 2x and 3x slower
HIP_AMPLITUDE = 0.4  # rad (the hips' range is +-30 deg = 0.52 rad)
ANKLE_LIFT = 0.4  # rad less ankle bend in the swing half (ankle range 30-70 deg; the start pose's 1 rad)
KP = 2.0  # ctrl per rad of joint error (16 N m per unit ctrl); the joints' own damping damps it
EXPLORE_NOISE, EXPLORE_RANDOM = 0.1, 0.2  # HAC's level-0 exploration, as the pendulum's scripted stream
LEG_ANGLE = np.deg2rad([45.0, 135.0, 225.0, 315.0])  # legs 1-4 (front_left, front_right, back, right_back)
ANKLE_SIGN = np.array([1.0, -1.0, -1.0, 1.0])  # legs 2 and 3 bend their ankles the negative way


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


def episode_start(env: AntReacher, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(goal, start qpos) of one episode, as `AntReacher.reset` with the goal drawn first."""
    goal = rng.uniform(np.asarray(env.end_goal_space.low), np.asarray(env.end_goal_space.high))
    xy = rng.uniform(-START_RANGE, START_RANGE, 2)
    while np.sum((xy - goal[:2]) ** 2) <= MIN_START_GOAL_DIST**2:
        xy = rng.uniform(-START_RANGE, START_RANGE, 2)
    return goal, np.r_[xy, INIT_Z, INIT_QUAT, INIT_JOINTS]


def goal_hits(env: AntReacher, next_obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Whether each next observation's torso (x, y, z) is within the end-goal thresholds of `goal`."""
    return np.all(np.abs(next_obs[..., :3] - goal) <= np.asarray(env.end_goal_thresholds), axis=-1)


def _random_episode(env, model, data, sign, qpos0, goal, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(obs, action, next_obs) of one random-policy episode: one open-loop rollout of the whole budget, cut
    after the first goal hit, with the generator rewound to where the step loop would have left it."""
    T, fs = env.max_actions, env.frame_skip
    lo, hi = np.asarray(env.action_space.low), np.asarray(env.action_space.high)
    mujoco.mj_resetData(model, data)
    data.qpos[:] = qpos0
    state0 = np.empty(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS))
    mujoco.mj_getState(model, data, state0, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    before = rng.bit_generator.state
    act = rng.uniform(lo, hi, (T, len(lo))).astype(np.float32)  # the same draws as T calls of shape (8,)
    ctrl = np.repeat(sign * np.clip(act, -1.0, 1.0), fs, axis=0)[None]
    states, _ = mujoco.rollout.rollout(model, data, state0[None], ctrl)
    # FULLPHYSICS state = time, qpos, qvel, ...: the state after each action's last physics step
    nxt = states[0, fs - 1 :: fs, 1 : 1 + N_QPOS + N_QVEL].astype(np.float32)
    hit = np.flatnonzero(goal_hits(env, nxt, goal))
    n = T if hit.size == 0 else int(hit[0]) + 1
    if n < T:  # the loop would have drawn only n actions
        rng.bit_generator.state = before
        rng.uniform(lo, hi, (n, len(lo)))
    obs0 = np.r_[qpos0, np.zeros(N_QVEL)].astype(np.float32)
    return np.concatenate([obs0[None], nxt[: n - 1]]), act[:n], nxt[:n]


def joint_index(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per actuator: its joint's qpos index, leg (0-3) and whether it is a hip."""
    jnt = model.actuator_trnid[:, 0]
    names = [model.joint(j).name for j in jnt]
    leg = np.asarray([int(n.split("_")[-1]) - 1 for n in names])
    return model.jnt_qposadr[jnt], leg, np.asarray([n.startswith("hip") for n in names])


def gait_action(obs: np.ndarray, goal: np.ndarray, t: int, joints: tuple) -> np.ndarray:
    """The scripted gait's command at action `t` of an episode (before exploration), in [-1, 1]^8.

    Leg k's hip sweeps its foot tangentially (the hip axis is the torso's z), so a stance sweep of amplitude
    a_k = A (d . t_k) along the leg's tangent t_k pushes the torso along d, the goal's direction in the torso's
    frame (the ant is X-shaped: every direction is a walking direction, no turning needed). Trot: legs 1 and 3
    half a period from legs 2 and 4; a leg's ankle bends less (lifts) in its swing half."""
    qadr, leg, hip = joints
    w, x, y, z = obs[3:7]
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    g = goal[:2] - obs[:2]
    c, s = np.cos(yaw), np.sin(yaw)
    d = np.array([c * g[0] + s * g[1], -s * g[0] + c * g[1]])
    d = d / (np.linalg.norm(d) + 1e-9)
    tangent = np.stack([-np.sin(LEG_ANGLE), np.cos(LEG_ANGLE)], 1)
    phase = 2 * np.pi * t / GAIT_PERIOD + np.array([0.0, np.pi, 0.0, np.pi])
    hip_target = HIP_AMPLITUDE * (tangent @ d) * np.cos(phase)
    bend = np.abs(INIT_JOINTS[1]) - ANKLE_LIFT * (np.sin(phase) < 0)
    target = np.where(hip, hip_target[leg], (ANKLE_SIGN * bend)[leg])
    return np.clip(KP * (target - obs[qadr]), -1.0, 1.0)


def scripted_episode(
    env: AntReacher,
    model: mujoco.MjModel,
    data: mujoco.MjData,
    sign: np.ndarray,
    qpos0: np.ndarray,
    goal: np.ndarray,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(obs, action, next_obs) of one scripted episode (a closed loop: step by step)."""
    joints = joint_index(model)
    mujoco.mj_resetData(model, data)
    data.qpos[:] = qpos0
    mujoco.mj_forward(model, data)
    o = np.r_[data.qpos, data.qvel]
    obs, act, nxt = [], [], []
    for t in range(env.max_actions):
        # mode-aware: the command is sign x gait, so the motors get the gait (AntReacher.step multiplies by sign)
        a = sign * gait_action(o, goal, t, joints) + EXPLORE_NOISE * rng.normal(size=model.nu)
        if rng.uniform() < EXPLORE_RANDOM:
            a = rng.uniform(-1.0, 1.0, model.nu)
        a = np.clip(a, -1.0, 1.0).astype(np.float32)
        data.ctrl[:] = sign * a
        for _ in range(env.frame_skip):
            mujoco.mj_step(model, data)
        o2 = np.r_[data.qpos, data.qvel]
        obs.append(o), act.append(a), nxt.append(o2)
        o = o2
        if goal_hits(env, o2, goal):
            break
    return np.asarray(obs, np.float32), np.stack(act), np.asarray(nxt, np.float32)


def rollouts(
    env: AntReacher, modes: str, episode_modes: np.ndarray, seed: int, policy: str = "random"
) -> dict[str, np.ndarray]:
    """One seed's episodes, flat: obs, action, next_obs, end, mode (valid steps only), and each episode's goal."""
    if policy not in POLICIES:
        raise ValueError(f"ant stream policy '{policy}': allowed one of {list(POLICIES)}")
    episode = _random_episode if policy == "random" else scripted_episode
    rng = np.random.default_rng(seed)
    models = mode_models(env, modes)
    datas = [mujoco.MjData(m) for m, _ in models]
    parts, goals = [], []
    for m in episode_modes:
        model, sign = models[int(m)]
        goal, qpos0 = episode_start(env, rng)
        obs, act, nxt = episode(env, model, datas[int(m)], sign, qpos0, goal, rng)
        end = np.zeros(len(obs), bool)
        end[-1] = True  # a goal hit or the budget's last action
        parts.append((obs, act, nxt, end, np.full(len(obs), int(m), np.int32)))
        goals.append(goal)
    obs, act, nxt, end, mode = (np.concatenate(x) for x in zip(*parts, strict=True))
    return dict(obs=obs, action=act, next_obs=nxt, end=end, mode=mode, goal=np.asarray(goals))
