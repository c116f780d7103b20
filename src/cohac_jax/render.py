"""Pictures of episodes (thesis figures 5.1 and 5.2): one greedy test episode of a trained run, drawn.

Stages, top to bottom:
  `load_run`   a results directory (a preset's or one agent's) -> config, static agent and one run's state,
               restored from the newest checkpoint with the same code that resumes a run.
  `rollout`    one greedy test episode of that run on the host, one jitted `hac.acting.step` per primitive action,
               with the detector scoring (never learning) as in a test phase: per step the observation,
               every level's current goal, the true mode and the module the moduled level acted with.
  `draw_pendulum`  a recorded pendulum episode -> matplotlib frames (pole, goal region, ghost subgoals).
  `draw_ant`   a recorded ant episode -> MuJoCo offscreen frames (EGL or OSMesa) with goal markers.
  `save`       either -> an animated GIF (and an MP4 where ffmpeg is present, on PATH or from the
               `imageio-ffmpeg` package); `save_frame` one PNG.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from dataclasses import dataclass
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from cohac_jax.envs.base import mode_params
from cohac_jax.experiment import programs as protocol
from cohac_jax.experiment.agents import Agent
from cohac_jax.experiment.config import ExperimentConfig
from cohac_jax.hac import acting as hac_acting
from cohac_jax.hac import episode as H
from cohac_jax.hac import structure

PyTree = Any
RENDER_PHASE = 10_000  # the test-key phase of a rendered episode (as `api.evaluate`): disjoint from training's


class RenderError(RuntimeError):
    """The directory, agent, seed or mode cannot be rendered as asked."""


# ----------------------------------------------------------------------------------------------
# Loading a trained run
# ----------------------------------------------------------------------------------------------
def config_from_dict(d: dict) -> ExperimentConfig:
    """A results directory's config.json -> the ExperimentConfig that wrote it."""
    from cohac_jax.experiment.presets import SECTIONS, _section

    sections = {k: _section(k, d.get(k, {})) for k in SECTIONS}
    rest = {k: d[k] for k in ("agent", "moduled_level") if k in d}
    return ExperimentConfig(seeds=tuple(d["seeds"]), population=tuple(d.get("population", ())), **rest, **sections)


def run_directory(directory: str, agent: str | None = None) -> str:
    """The agent's results directory: DIR itself if it holds a run, else DIR/<agent> of a preset directory
    (its first agent by default)."""
    if not os.path.isdir(directory):
        raise RenderError(f"results directory not found: {directory}")
    preset_file = os.path.join(directory, "preset.json")
    if os.path.exists(preset_file):
        with open(preset_file) as f:
            labels = json.load(f)["labels"]
        label = labels[0] if agent is None else agent
        if label not in labels:
            raise RenderError(f"--agent {agent!r}: not in {directory} (has {labels})")
        directory = os.path.join(directory, label)
    if not os.path.exists(os.path.join(directory, "config.json")):
        raise RenderError(f"{directory} is not a cohac-jax results directory (no config.json, no preset.json)")
    return directory


@dataclass
class LoadedRun:
    directory: str
    config: ExperimentConfig
    agent: Agent
    state: structure.TrainState  # batched over runs
    chunk: int  # the checkpoint's chunk


def load_run(directory: str, agent: str | None = None) -> LoadedRun:
    """Config, static agent and the batched state of the newest checkpoint of a results directory."""
    from cohac_jax.checkpoint import Checkpointer, fingerprint

    run_dir = run_directory(directory, agent)
    with open(os.path.join(run_dir, "config.json")) as f:
        raw = json.load(f)
    cfg = config_from_dict(raw)
    if agent is not None and os.path.exists(os.path.join(run_dir, "config.json")) and run_dir == directory:
        if agent != cfg.agent:
            raise RenderError(f"--agent {agent!r}: {directory} holds a run of agent {cfg.agent!r}")
    ckpt_dir = os.path.join(run_dir, "checkpoints")
    if not os.path.isdir(ckpt_dir):
        raise RenderError(f"{run_dir} has no checkpoints (trained with --no-checkpoint?): nothing to render")
    built = protocol.build_agent(cfg)
    like = protocol.init_state(built, cfg)
    ckpt = Checkpointer(ckpt_dir)
    try:
        step = ckpt.latest()
        if step is None:
            raise RenderError(f"{ckpt_dir} holds no finished checkpoint: nothing to render")
        state, meta = ckpt.restore(step, like, fingerprint(raw))
    finally:
        ckpt.close()
    return LoadedRun(run_dir, cfg, built, state, int(meta["chunk"]))


# ----------------------------------------------------------------------------------------------
# One greedy episode, step by step
# ----------------------------------------------------------------------------------------------
@dataclass
class EpisodeTrace:
    """One recorded episode; arrays have a leading axis of primitive steps T (obs: T + 1, the last after
    the final action)."""

    env: str
    obs: np.ndarray  # (T + 1, obs_dim)
    goals: list[np.ndarray]  # per level (T, goal_dim): the goal each level pursued during step t
    action: np.ndarray  # (T, action_dim)
    module: np.ndarray  # (T,) the module the moduled level acted with
    true_mode: int
    success: bool
    thresholds: list[tuple[float, ...]]  # per level, of its goal space
    agent: str
    seed: int
    moduled_level: int
    meta: dict = dataclasses.field(default_factory=dict)

    @property
    def steps(self) -> int:
        return len(self.action)


def _pick_run(cfg: ExperimentConfig, seed: int | None) -> int:
    seeds = cfg.run_seeds
    if seed is None:
        return 0
    if seed not in seeds:
        raise RenderError(f"--seed {seed}: this run has seeds {sorted(set(seeds))}")
    return seeds.index(seed)


@partial(jax.jit, static_argnums=(0,))
def _init(agent: Agent, env_params: PyTree, key: jax.Array) -> hac_acting.Core:
    return hac_acting.init_episode(agent.hac, env_params, key, False)


# one compiled program per agent: the mode, the run and the networks are arguments
@partial(jax.jit, static_argnums=(0,))
def _advance(agent: Agent, acting, env_params, modules, context, core: hac_acting.Core, ts: PyTree):
    """One primitive step of a test episode as `hac.acting.collect`'s loop body does it for one run: the moduled
    level acts with the detector's active module, then the detector scores the transition (no learning)."""
    tracker, ml = agent.wiring.tracker, agent.wiring.moduled_level
    mods = modules if tracker is None else modules.at[ml].set(tracker.active(ts))
    running = ~core.done
    new, _, (o, a, o2) = hac_acting.step(
        agent.hac, acting, env_params, mods, context, core, tuple(() for _ in agent.hac.levels), False
    )
    if tracker is not None:
        ts = tracker.observe(ts, o, a, o2, running, record=False)
    return new, ts, mods[ml]


def rollout(run: LoadedRun, seed: int | None = None, mode: int = 0, episode: int = 0) -> EpisodeTrace:
    """One greedy test episode of one run in `mode`, on the host: the real `hac.acting.step` (jitted once, called
    per primitive action) and, for a detector, its `observe`/`active` exactly as `hac.acting.collect`'s test loop
    (it scores and switches, never learns), starting from the detector state that training left."""
    cfg, agent = run.config, run.agent
    n_modes = cfg.env.n_modes
    if not (isinstance(mode, int) and 0 <= mode < n_modes):
        raise RenderError(f"--mode {mode}: the mode set {cfg.env.modes!r} has modes 0..{n_modes - 1}")
    r = _pick_run(cfg, seed)
    hac, wiring = agent.hac, agent.wiring
    one = jax.tree_util.tree_map(lambda x: x[r], run.state)
    env_params = mode_params(hac.env.mode_table(cfg.env.modes), jnp.asarray(mode))
    modules, context = H._inputs(hac, wiring, jnp.asarray([mode], jnp.int32))
    modules, context = modules[0], context[0]
    # the key a test phase would give this run's episode `episode` in `mode`
    key = protocol.test_keys(cfg, RENDER_PHASE)[r]
    key = jax.random.fold_in(jax.random.fold_in(key, mode), episode)
    acting = structure.AgentState(one.agent.levels, (), one.agent.hp)
    core = _init(agent, env_params, key)
    ts = one.tracker
    obs, goals, actions, used = [np.asarray(core.obs)], [], [], []
    while not bool(core.done):
        core, ts, m = _advance(agent, acting, env_params, modules, context, core, ts)
        obs.append(np.asarray(core.obs))
        goals.append([np.asarray(g) for g in core.goals])  # set top-down at the start of this step
        actions.append(np.asarray(core.actions[0]))
        used.append(int(m))
    return EpisodeTrace(
        env=cfg.env.name,
        obs=np.stack(obs),
        goals=[np.stack([g[i] for g in goals]) for i in range(hac.L)],
        action=np.stack(actions),
        module=np.asarray(used),
        true_mode=mode,
        success=bool(core.success),
        thresholds=[lv.thresholds for lv in hac.levels],
        agent=cfg.agent,
        seed=cfg.run_seeds[r],
        moduled_level=wiring.moduled_level,
        meta={"modes": cfg.env.modes, "n_modes": n_modes, "chunk": run.chunk, "directory": run.directory},
    )


# ----------------------------------------------------------------------------------------------
# Drawing: the pendulum
# ----------------------------------------------------------------------------------------------
LEVEL_COLOURS = ("tab:orange", "tab:green", "tab:purple", "tab:brown")


def _frames(steps: int, every: int, max_frames: int | None) -> np.ndarray:
    idx = np.arange(0, steps + 1, every)
    if idx[-1] != steps:
        idx = np.append(idx, steps)  # always show the end
    if max_frames is not None and len(idx) > max_frames:
        idx = idx[:max_frames]
    return idx


def _mode_strip(strip, trace: EpisodeTrace):
    """The strip under an episode: the true mode and the module the moduled level acted with, per step;
    returns the cursor line that follows the frame."""
    T = trace.steps
    t = np.arange(T)
    strip.step(t, np.full(T, trace.true_mode), where="post", color="tab:blue", lw=2, label="true mode")
    strip.step(t, trace.module, where="post", color="tab:red", lw=1.2, ls="--", label="active module")
    top = max(int(trace.module.max()), trace.true_mode, trace.meta.get("n_modes", 1) - 1)
    strip.set_ylim(-0.4, top + 0.4)
    strip.set_yticks(range(top + 1))
    strip.set_xlim(0, max(T, 1))
    strip.set_xlabel("primitive step", fontsize=8)
    strip.tick_params(labelsize=7)
    strip.legend(loc="upper right", fontsize=7, frameon=False, ncol=2)
    return strip.axvline(0, color="grey", lw=1)


def _title(trace: EpisodeTrace) -> str:
    title = f"{trace.agent} seed {trace.seed}, mode {trace.true_mode} ({trace.meta.get('modes', '')})"
    return title + (" - success" if trace.success else " - no success")


def draw_pendulum(trace: EpisodeTrace, every: int = 5, max_frames: int | None = None):
    """A matplotlib animation of a pendulum episode: the pole, the end-goal region, each level's current
    subgoal as a ghost pole, and a strip with the true mode and the moduled level's active module.
    Returns (figure, update(k) that draws frame k, frame indices); frame k shows the state after `frames[k]`
    primitive actions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Wedge

    T, L = trace.steps, len(trace.goals)
    theta = np.arctan2(trace.obs[:, 1], trace.obs[:, 0])
    frames = _frames(T, every, max_frames)
    fig, (ax, strip) = plt.subplots(2, 1, figsize=(4.2, 5.4), gridspec_kw={"height_ratios": [4, 1.1]})
    ax.set_xlim(-1.25, 1.25)
    ax.set_ylim(-1.25, 1.25)
    ax.set_aspect("equal")
    ax.axis("off")
    # theta = 0 is upright; x = sin(theta), y = cos(theta)
    end_goal, end_thr = trace.goals[L - 1][0], trace.thresholds[L - 1]
    lo, hi = np.degrees(end_goal[0] - end_thr[0]), np.degrees(end_goal[0] + end_thr[0])
    ax.add_patch(Wedge((0, 0), 1.15, 90 - hi, 90 - lo, color="tab:blue", alpha=0.15, label="end-goal region"))
    ghosts = []
    for i in range(L - 1):  # goals[i] is the subgoal level i + 1 set for level i
        (g,) = ax.plot([], [], "-", lw=5, alpha=0.35, color=LEVEL_COLOURS[i % 4], label=f"level {i + 1} subgoal")
        ghosts.append(g)
    (pole,) = ax.plot([], [], "-", lw=6, color="black", solid_capstyle="round")
    (bob,) = ax.plot([], [], "o", ms=14, color="tab:red")
    ax.plot([0], [0], "o", ms=6, color="grey")
    info = ax.text(-1.2, 1.18, "", fontsize=8, va="top", family="monospace")
    ax.legend(loc="lower left", fontsize=7, frameon=False)
    ax.set_title(_title(trace), fontsize=9)

    cursor = _mode_strip(strip, trace)
    fig.tight_layout()

    def update(k: int):
        s = int(frames[k])
        x, y = np.sin(theta[s]), np.cos(theta[s])
        pole.set_data([0, x], [0, y])
        bob.set_data([x], [y])
        g_step = min(s, T - 1)
        for i, g in enumerate(ghosts):
            a = trace.goals[i][g_step][0]
            g.set_data([0, np.sin(a)], [0, np.cos(a)])
        m = trace.module[g_step] if T else 0
        info.set_text(f"step {s:4d}/{T}  theta {theta[s]:+.2f}  dtheta {trace.obs[s, 2]:+.2f}\nmodule {m}")
        cursor.set_xdata([s, s])
        return [pole, bob, info, cursor, *ghosts]

    return fig, update, frames


# ----------------------------------------------------------------------------------------------
# Drawing: the ant reacher (MuJoCo's offscreen renderer)
# ----------------------------------------------------------------------------------------------
GL_BACKENDS = ("egl", "osmesa")  # EGL on a GPU machine; OSMesa (Debian's libosmesa6) on a CPU-only one
MARKER_RGBA = ((0.9, 0.1, 0.1, 0.6), (1.0, 0.55, 0.0, 0.6), (0.1, 0.7, 0.2, 0.6), (0.55, 0.2, 0.8, 0.6))


def ant_markers(trace: EpisodeTrace, frames: np.ndarray) -> np.ndarray:
    """(F, L, 3) marker positions per frame: the end goal (top level's goal), then level 1's subgoal, level 2's,
    ... (level i + 1's subgoal is level i's goal: its x, y, z)."""
    L = len(trace.goals)
    out = []
    for s in frames:
        g = min(int(s), trace.steps - 1)
        out.append([trace.goals[L - 1][g][:3]] + [trace.goals[i][g][:3] for i in range(L - 1)])
    return np.asarray(out, np.float32)


def mujoco_images(qpos: np.ndarray, markers: np.ndarray, width: int = 400, height: int = 300) -> np.ndarray:
    """(F, H, W, 3) uint8 frames of the ant at `qpos` (F, 15) with spheres at `markers` (F, K, 3), drawn by
    `mujoco.Renderer` with whatever MUJOCO_GL this process started with."""
    import mujoco

    from cohac_jax.envs.ant_reacher import build_mj_model

    model = build_mj_model()
    data = mujoco.MjData(model)
    renderer = mujoco.Renderer(model, height, width)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = (0.0, 0.0, 0.0)
    cam.distance, cam.elevation, cam.azimuth = 34.0, -80.0, 90.0  # the whole 19 x 19 arena
    images = []
    try:
        for q, ms in zip(qpos, markers, strict=True):
            data.qpos[:] = q
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, cam)
            scene = renderer.scene
            for k, pos in enumerate(ms):
                if scene.ngeom >= scene.maxgeom:
                    break
                mujoco.mjv_initGeom(
                    scene.geoms[scene.ngeom],
                    mujoco.mjtGeom.mjGEOM_SPHERE,
                    np.array([0.5 if k == 0 else 0.35, 0.0, 0.0]),
                    np.asarray(pos, np.float64),
                    np.eye(3).ravel(),
                    np.asarray(MARKER_RGBA[k % len(MARKER_RGBA)], np.float32),
                )
                scene.ngeom += 1
            images.append(renderer.render().copy())
    finally:
        renderer.close()
    return np.stack(images)


def _images_main(src: str, dst: str) -> None:
    """Child-process entry (`_ant_images`): MuJoCo picks its GL backend once, at import, from MUJOCO_GL."""
    with np.load(src) as f:
        images = mujoco_images(f["qpos"], f["markers"], int(f["width"]), int(f["height"]))
    np.save(dst, images)


def ant_images(qpos: np.ndarray, markers: np.ndarray, width: int = 400, height: int = 300) -> tuple[np.ndarray, str]:
    """`mujoco_images` with a working GL backend: the one MUJOCO_GL names, else EGL then OSMesa, each tried
    in a child process (this process imported MuJoCo already, so its backend is fixed). Returns the frames
    and the backend that drew them; raises RenderError naming what to install when none works."""
    import subprocess
    import sys
    import tempfile

    named = os.environ.get("MUJOCO_GL", "").lower()
    if named in GL_BACKENDS:
        return mujoco_images(qpos, markers, width, height), named
    errors = []
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = os.path.join(tmp, "in.npz"), os.path.join(tmp, "out.npy")
        np.savez(src, qpos=qpos, markers=markers, width=width, height=height)
        for backend in GL_BACKENDS:
            env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
            code = f"from cohac_jax.render import _images_main; _images_main({src!r}, {dst!r})"
            p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
            if p.returncode == 0 and os.path.exists(dst):
                return np.load(dst), backend
            errors.append(f"{backend}: {(p.stderr.strip().splitlines() or ['failed'])[-1]}")
    raise RenderError(
        "MuJoCo's offscreen renderer found no OpenGL backend: it needs EGL (a GPU driver, libEGL) or OSMesa "
        "(on Debian/Ubuntu: apt-get install libosmesa6; then MUJOCO_GL=osmesa). Tried " + "; ".join(errors)
    )


def draw_ant(trace: EpisodeTrace, every: int = 5, max_frames: int | None = None, width: int = 400, height: int = 300):
    """An ant-reacher episode: MuJoCo frames with the end goal (red) and each level's subgoal (orange, green,
    ...) as spheres, over the true-mode / active-module strip. Returns (figure, update(k), frame indices)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    frames = _frames(trace.steps, every, max_frames)
    images, backend = ant_images(trace.obs[frames, :15], ant_markers(trace, frames), width, height)
    fig, (ax, strip) = plt.subplots(
        2, 1, figsize=(width / 80, height / 80 + 1.3), gridspec_kw={"height_ratios": [4, 1]}
    )
    ax.axis("off")
    ax.set_title(_title(trace), fontsize=9)
    shown = ax.imshow(images[0])
    info = ax.text(4, 14, "", fontsize=8, color="white", family="monospace", bbox={"facecolor": "black", "alpha": 0.6})
    names = ["end goal"] + [f"level {i + 1} subgoal" for i in range(len(trace.goals) - 1)]
    handles = [Patch(color=MARKER_RGBA[k % len(MARKER_RGBA)][:3], label=n) for k, n in enumerate(names)]
    ax.legend(handles=handles, loc="lower right", fontsize=7, framealpha=0.8)
    cursor = _mode_strip(strip, trace)
    fig.tight_layout()

    def update(k: int):
        s = int(frames[k])
        shown.set_data(images[k])
        m = trace.module[min(s, trace.steps - 1)]
        info.set_text(f"step {s:4d}/{trace.steps}  module {m}  (MuJoCo, {backend})")
        cursor.set_xdata([s, s])
        return [shown, info, cursor]

    return fig, update, frames


DRAW = {"pendulum": draw_pendulum, "ant_reacher": draw_ant}


def ffmpeg_exe() -> str | None:
    """The ffmpeg that writes MP4s: the one on PATH, else the binary the `imageio-ffmpeg` package ships (the `dev`
    extra installs it, so the MP4 path is tested on a machine without ffmpeg); None when neither is there."""
    found = shutil.which("ffmpeg")
    if found:
        return found
    try:
        import imageio_ffmpeg
    except ImportError:
        return None
    try:
        return imageio_ffmpeg.get_ffmpeg_exe()
    except RuntimeError:  # the package is there but its binary is not (an unsupported platform)
        return None


def save(
    trace: EpisodeTrace, out: str, every: int = 5, max_frames: int | None = None, fps: int = 20, progress: bool = False
) -> list[str]:
    """Write the episode as an animated GIF at `out` (and an MP4 beside it where `ffmpeg_exe` finds an ffmpeg).
    `progress`: frames drawn of total (a bar on a terminal, plain lines elsewhere). Returns the files written."""
    from cohac_jax.progress import Progress

    if trace.env not in DRAW:
        raise RenderError(f"drawing env {trace.env!r} is not supported (have {list(DRAW)})")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FFMpegWriter, FuncAnimation, PillowWriter

    if every < 1:
        raise RenderError(f"--every = {every} is invalid: allowed a positive int")
    fig, update, frames = DRAW[trace.env](trace, every, max_frames)
    anim = FuncAnimation(fig, update, frames=len(frames), blit=False)
    written = []
    parent = os.path.dirname(os.path.abspath(out))
    os.makedirs(parent, exist_ok=True)
    ffmpeg = ffmpeg_exe()
    files = 2 if ffmpeg else 1
    bar = Progress(files * len(frames), f"render {os.path.basename(out)}", unit="frame", enabled=progress)
    try:
        for k in range(files):
            what = ["gif", "mp4"][k]
            path = out if k == 0 else os.path.splitext(out)[0] + ".mp4"
            tmp = f"{path}.tmp.{what}"  # atomic: a half-written file never sits at its path
            writer = PillowWriter(fps=fps) if k == 0 else FFMpegWriter(fps=fps)
            done = k * len(frames)
            # matplotlib's writer runs the ffmpeg that rcParams names: the one found, for this save only
            with plt.rc_context({"animation.ffmpeg_path": ffmpeg} if k == 1 else {}):
                anim.save(tmp, writer=writer, progress_callback=lambda i, n, d=done, w=what: bar.update(d + i + 1, [w]))
            os.replace(tmp, path)
            written.append(path)
    finally:
        bar.close()
        plt.close(fig)
    return written


def save_frame(trace: EpisodeTrace, out: str, step: int) -> str:
    """One frame (the state after `step` primitive actions) as a PNG."""
    import matplotlib.pyplot as plt

    step = min(max(step, 0), trace.steps)
    fig, update, frames = DRAW[trace.env](trace, max(step, 1), 2)  # frames [0, step]: draw only those
    try:
        update(1 if step else 0)
        fig.savefig(out, dpi=100)
    finally:
        plt.close(fig)
    return out
