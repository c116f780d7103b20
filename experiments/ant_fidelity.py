"""Fidelity of the ant reacher's `physics="fast"` against `"thesis"` (`envs/ant_reacher.py`, `PHYSICS`). Writes
docs/results/ant_fidelity.json and prints a markdown summary.

    PYTHONPATH=src python experiments/ant_fidelity.py [--episodes=100] [--random_episodes=100] [--state_episodes=10]
        [--state_actions=200] [--out=docs/results/ant_fidelity.json] [--fast=timestep:0.012,frame_skip:25]

`--fast` evaluates a candidate: `PHYSICS["fast"]` with these fields changed, in this process only (the JSON's
`fast_settings` records what ran).

The thesis model runs in MuJoCo's C engine (float64; its MJX copy costs ~60 ms per action on a CPU and differs from
it only in the friction pyramid's frame, tests/test_ant.py); the fast model runs as the env runs it, in MJX
(`AntReacher.step`, float32), and also in C for reference. Modes: torque_sign (mode 1 negates every action).

  goal_rate      the scripted trot (`ant_streams.gait_action` with HAC's level-0 exploration, mode-aware as the
                 scripted stream: command = sign x gait) from `--episodes` starts and goals per mode (seeds
                 1000 + i, `ant_streams.episode_start`), 1000 actions at most; the fraction that reach the end-goal
                 thresholds, per physics.
  displacement   one action of the fast model from states of thesis trajectories (the scripted trot in the mode,
                 and uniform random actions x the mode's sign; `--state_episodes` x `--state_actions` each) with the
                 thesis trajectory's action: |d_fast - d_thesis| / |d_thesis| for the torso's xy displacement d over
                 the action (median), also the magnitude-only error, heading change and height errors.
  random         `--random_episodes` episodes of 1000 uniform random actions (half in each mode) from the same
                 starts with the same actions in both models: per-action torso displacement, |heading change| and
                 height (distributions: open-loop trajectories diverge), and the fast model's blow-ups (episodes
                 with a non-finite state, |qvel| > 100, torso z outside [0, 3] m or |x|, |y| > 11.75 m)."""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from importlib import metadata

import jax
import jax.numpy as jnp
import mujoco
import mujoco.rollout
import numpy as np

from cohac_jax.bench import ant_streams as S
from cohac_jax.envs import make_env, mode_params
from cohac_jax.envs.ant_reacher import N_QPOS, N_QVEL, PHYSICS

args = dict(a[2:].split("=", 1) for a in sys.argv[1:])
N_GOAL = int(args.get("episodes", 100))
N_RANDOM = int(args.get("random_episodes", 100))
N_STATE_EP = int(args.get("state_episodes", 10))
STATE_T = int(args.get("state_actions", 200))
OUT = args.get("out", "docs/results/ant_fidelity.json")
MODES = (0, 1)
if args.get("fast"):
    changes = dict(kv.split(":", 1) for kv in args["fast"].split(","))
    base = PHYSICS["fast"]
    PHYSICS["fast"] = dataclasses.replace(base, **{k: type(getattr(base, k))(v) for k, v in changes.items()})

THESIS = make_env("ant_reacher", physics="thesis")
FAST = make_env("ant_reacher", physics="fast")
TABLE = FAST.mode_table("torque_sign")
SIGN = {m: np.asarray(FAST.build_mode_table(FAST.table_of("torque_sign")).action_sign[m], np.float64) for m in MODES}


def yaw(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q[..., 3], q[..., 4], q[..., 5], q[..., 6]
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def wrap(a: np.ndarray) -> np.ndarray:
    return np.angle(np.exp(1j * a))


# ---------------------------------------------------------------------------------------------------------------
# the fast model under MJX: one batched, jitted env step (per-episode mode params), reused by every section
# ---------------------------------------------------------------------------------------------------------------
@jax.jit
def _fast_step(params, state, action):
    return jax.vmap(FAST.step)(params, state, action)


@jax.jit
def _fast_states(params, qpos, qvel, warm):
    def one(p, q, v, w):
        return FAST.make_state(q, v, p).replace(qacc_warmstart=w)

    return jax.vmap(one)(params, qpos, qvel, warm)


def _params(modes: np.ndarray):
    return jax.vmap(lambda m: mode_params(TABLE, m))(jnp.asarray(modes, jnp.int32))


# ---------------------------------------------------------------------------------------------------------------
# goal rate of the scripted trot
# ---------------------------------------------------------------------------------------------------------------
def goal_rate_c(env, mode: int, n: int) -> tuple[float, float]:
    m = env.mj_model
    d = mujoco.MjData(m)
    hits, lens = 0, []
    for e in range(n):
        rng = np.random.default_rng(1000 + e)
        goal, q0 = S.episode_start(env, rng)
        _, _, nxt = S.scripted_episode(env, m, d, SIGN[mode], q0, goal, rng)
        hits += bool(S.goal_hits(env, nxt[-1], goal))
        lens.append(len(nxt))
    return hits / n, float(np.mean(lens))


def goal_rate_fast_mjx(mode: int, n: int) -> tuple[float, float]:
    """The scripted episode of `ant_streams.scripted_episode`, n episodes side by side in MJX (the same random
    draws per episode, in the same order)."""
    joints = S.joint_index(FAST.mj_model)
    rngs = [np.random.default_rng(1000 + e) for e in range(n)]
    starts = [S.episode_start(FAST, r) for r in rngs]
    goals = np.stack([g for g, _ in starts])
    params = _params(np.full(n, mode))
    state = _fast_states(
        params,
        jnp.asarray(np.stack([q for _, q in starts]), jnp.float32),
        jnp.zeros((n, N_QVEL)),
        jnp.zeros((n, N_QVEL)),
    )
    obs = np.asarray(jax.vmap(FAST.observe)(state), np.float64)
    done = np.zeros(n, bool)
    length = np.full(n, FAST.max_actions)
    for t in range(FAST.max_actions):
        act = np.zeros((n, 8), np.float32)
        for i in range(n):
            if done[i]:
                continue
            a = SIGN[mode] * S.gait_action(obs[i], goals[i], t, joints) + S.EXPLORE_NOISE * rngs[i].normal(size=8)
            if rngs[i].uniform() < S.EXPLORE_RANDOM:
                a = rngs[i].uniform(-1.0, 1.0, 8)
            act[i] = np.clip(a, -1.0, 1.0)
        state = _fast_step(params, state, jnp.asarray(act))
        obs = np.asarray(jax.vmap(FAST.observe)(state), np.float64)
        hit = ~done & S.goal_hits(FAST, obs, goals)
        length[hit] = t + 1
        done |= hit
        if done.all():
            break
    return float(done.mean()), float(length.mean())


# ---------------------------------------------------------------------------------------------------------------
# one action from thesis states
# ---------------------------------------------------------------------------------------------------------------
def thesis_states(mode: int) -> dict[str, np.ndarray]:
    """States before each action of thesis-C trajectories (scripted trot and random actions, in `mode`), the
    action, and the thesis's qpos after it."""
    m = THESIS.mj_model
    d = mujoco.MjData(m)
    joints = S.joint_index(m)
    rng = np.random.default_rng(500 + mode)
    rows = {k: [] for k in ("qpos", "qvel", "warm", "action", "next_qpos", "policy")}
    for _ in range(N_STATE_EP):
        for policy in ("scripted", "random"):
            goal, q0 = S.episode_start(THESIS, rng)
            mujoco.mj_resetData(m, d)
            d.qpos[:] = q0
            mujoco.mj_forward(m, d)
            for t in range(STATE_T):
                o = np.r_[d.qpos, d.qvel]
                if policy == "random":
                    a = rng.uniform(-1.0, 1.0, 8)
                else:
                    a = SIGN[mode] * S.gait_action(o, goal, t, joints) + S.EXPLORE_NOISE * rng.normal(size=8)
                    if rng.uniform() < S.EXPLORE_RANDOM:
                        a = rng.uniform(-1.0, 1.0, 8)
                    a = np.clip(a, -1.0, 1.0)
                for k, v in (("qpos", d.qpos), ("qvel", d.qvel), ("warm", d.qacc_warmstart), ("action", a)):
                    rows[k].append(np.array(v))
                rows["policy"].append(policy)
                d.ctrl[:] = SIGN[mode] * a
                for _ in range(THESIS.frame_skip):
                    mujoco.mj_step(m, d)
                rows["next_qpos"].append(d.qpos.copy())
    return {k: np.asarray(v) for k, v in rows.items()}


def one_action_fast_mjx(ref: dict, mode: int, chunk: int = 500) -> np.ndarray:
    out = []
    n = len(ref["qpos"])
    for i in range(0, n, chunk):
        sl = slice(i, min(i + chunk, n))
        k = sl.stop - sl.start
        pad = lambda x, k=k: np.concatenate([x, np.repeat(x[-1:], chunk - k, 0)])  # noqa: E731 (one program size)
        params = _params(np.full(chunk, mode))
        state = _fast_states(params, *(jnp.asarray(pad(ref[x][sl]), jnp.float32) for x in ("qpos", "qvel", "warm")))
        state = _fast_step(params, state, jnp.asarray(pad(ref["action"][sl]), jnp.float32))
        out.append(np.asarray(state.qpos, np.float64)[:k])
    return np.concatenate(out)


def one_action_c(env, ref: dict, mode: int) -> np.ndarray:
    m = env.mj_model
    d = mujoco.MjData(m)
    out = np.zeros_like(ref["next_qpos"])
    for i in range(len(out)):
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:], d.qacc_warmstart[:] = ref["qpos"][i], ref["qvel"][i], ref["warm"][i]
        d.ctrl[:] = SIGN[mode] * ref["action"][i]
        for _ in range(env.frame_skip):
            mujoco.mj_step(m, d)
        out[i] = d.qpos
    return out


def errors(ref: dict, out: np.ndarray) -> dict:
    q0, qt = ref["qpos"], ref["next_qpos"]
    dt, dv = qt[:, :2] - q0[:, :2], out[:, :2] - q0[:, :2]
    nt = np.maximum(np.linalg.norm(dt, axis=1), 1e-9)
    rel = np.linalg.norm(dv - dt, axis=1) / nt
    mag = np.abs(np.linalg.norm(dv, axis=1) - nt) / nt
    yaw_err = np.degrees(np.abs(wrap(wrap(yaw(out) - yaw(q0)) - wrap(yaw(qt) - yaw(q0)))))
    res = {}
    for name, sel in (
        ("all", slice(None)),
        ("scripted", ref["policy"] == "scripted"),
        ("random", ref["policy"] == "random"),
    ):
        res[name] = dict(
            states=int(np.ones(len(q0), bool)[sel].sum()),
            median_rel_error=float(np.median(rel[sel])),
            median_rel_error_magnitude=float(np.median(mag[sel])),
            median_abs_error_m=float(np.median(np.linalg.norm(dv - dt, axis=1)[sel])),
            mean_displacement_thesis_m=float(nt[sel].mean()),
            mean_displacement_fast_m=float(np.linalg.norm(dv, axis=1)[sel].mean()),
            median_heading_error_deg=float(np.median(yaw_err[sel])),
            median_height_error_m=float(np.median(np.abs(out[sel, 2] - qt[sel, 2]))),
            nonfinite=int((~np.isfinite(out[sel])).any(axis=1).sum()),
        )
    return res


# ---------------------------------------------------------------------------------------------------------------
# random-action episodes: per-action statistics in both models, blow-ups of the fast one
# ---------------------------------------------------------------------------------------------------------------
def random_episodes(n: int) -> dict:
    rng = np.random.default_rng(7)
    T = FAST.max_actions
    modes = np.arange(n) % 2
    starts = np.stack([S.episode_start(FAST, rng)[1] for _ in range(n)])
    acts = rng.uniform(-1.0, 1.0, (n, T, 8))
    # thesis, C: one open-loop rollout per episode
    m = THESIS.mj_model
    d = mujoco.MjData(m)
    thesis_q = np.zeros((n, T + 1, N_QPOS))
    for e in range(n):
        mujoco.mj_resetData(m, d)
        d.qpos[:] = starts[e]
        st0 = np.empty(mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS))
        mujoco.mj_getState(m, d, st0, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        ctrl = np.repeat(SIGN[int(modes[e])] * acts[e], THESIS.frame_skip, axis=0)[None]
        states, _ = mujoco.rollout.rollout(m, d, st0[None], ctrl)
        thesis_q[e, 0] = starts[e]
        thesis_q[e, 1:] = states[0, THESIS.frame_skip - 1 :: THESIS.frame_skip, 1 : 1 + N_QPOS]
    # fast, MJX: all episodes side by side
    params = _params(modes)
    state = _fast_states(params, jnp.asarray(starts, jnp.float32), jnp.zeros((n, N_QVEL)), jnp.zeros((n, N_QVEL)))
    fast_q = np.zeros((n, T + 1, N_QPOS))
    fast_q[:, 0] = starts
    vmax = np.zeros(n)
    for t in range(T):
        state = _fast_step(params, state, jnp.asarray(acts[:, t], jnp.float32))
        fast_q[:, t + 1] = np.asarray(state.qpos)
        vmax = np.fmax(vmax, np.abs(np.asarray(state.qvel)).max(axis=1))
    bad = (
        ~np.isfinite(fast_q).all(axis=(1, 2))
        | ~np.isfinite(vmax)
        | (vmax > 100)
        | (np.nanmin(fast_q[:, :, 2], axis=1) < 0)
        | (np.nanmax(fast_q[:, :, 2], axis=1) > 3)
        | (np.nanmax(np.abs(fast_q[:, :, :2]), axis=(1, 2)) > 11.75)
    )

    def stats(q):
        disp = np.linalg.norm(np.diff(q[:, :, :2], axis=1), axis=2)
        turn = np.degrees(np.abs(wrap(np.diff(yaw(q), axis=1))))
        return dict(
            mean_displacement_m=float(np.nanmean(disp)),
            median_displacement_m=float(np.nanmedian(disp)),
            mean_abs_heading_change_deg=float(np.nanmean(turn)),
            mean_height_m=float(np.nanmean(q[:, 1:, 2])),
            p5_height_m=float(np.nanpercentile(q[:, 1:, 2], 5)),
            mean_final_distance_from_start_m=float(np.nanmean(np.linalg.norm(q[:, -1, :2] - q[:, 0, :2], axis=1))),
        )

    return dict(
        episodes=n,
        actions=T,
        thesis_c=stats(thesis_q),
        fast_mjx=stats(fast_q),
        blowups=int(bad.sum()),
        blowup_episodes=np.flatnonzero(bad).tolist(),
        max_abs_qvel_fast=float(np.nanmax(vmax)),
    )


def main() -> None:
    t0 = time.time()
    res = dict(
        versions=dict(
            mujoco=mujoco.__version__,
            mujoco_mjx=metadata.version("mujoco-mjx"),
            jax=jax.__version__,
            device=str(jax.devices()[0]),
        ),
        fast_settings=dataclasses.asdict(PHYSICS["fast"]),
        sizes=dict(
            goal_episodes_per_mode=N_GOAL, random_episodes=N_RANDOM, state_episodes=N_STATE_EP, state_actions=STATE_T
        ),
        modes={},
    )
    for mode in MODES:
        r = {}
        g_t, l_t = goal_rate_c(THESIS, mode, N_GOAL)
        g_fc, l_fc = goal_rate_c(FAST, mode, N_GOAL)
        g_f, l_f = goal_rate_fast_mjx(mode, N_GOAL)
        r["goal_rate"] = {"thesis": g_t, "fast": g_f, "fast_c": g_fc}
        r["mean_episode_actions"] = {"thesis": l_t, "fast": l_f, "fast_c": l_fc}
        print(
            f"mode {mode}: goal rate thesis {g_t:.2f} fast {g_f:.2f} (fast C {g_fc:.2f})  {time.time() - t0:.0f}s",
            flush=True,
        )
        ref = thesis_states(mode)
        e_mjx = errors(ref, one_action_fast_mjx(ref, mode))
        e_c = errors(ref, one_action_c(FAST, ref, mode))
        r["median_displacement_error"] = e_mjx["all"]["median_rel_error"]
        r["one_action"] = {"fast": e_mjx, "fast_c": e_c}
        print(
            f"mode {mode}: median displacement error fast {r['median_displacement_error']:.3f} "
            f"(fast C {e_c['all']['median_rel_error']:.3f})  {time.time() - t0:.0f}s",
            flush=True,
        )
        res["modes"][str(mode)] = r
    res["random"] = random_episodes(N_RANDOM)
    res["blowups"] = {"fast": res["random"]["blowups"]}
    res["wall_s"] = time.time() - t0
    os.makedirs(os.path.dirname(OUT) or ".", exist_ok=True)
    with open(OUT, "w") as f:
        json.dump(res, f, indent=1)
    print(json.dumps(res["random"], indent=1))


if __name__ == "__main__":
    main()
