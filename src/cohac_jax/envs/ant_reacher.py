"""HAC's Ant Reacher on `mujoco.mjx` (SPEC section 2).

Model. The standard MuJoCo ant is read from the copy brax ships (`brax/envs/assets/ant.xml`) and edited
with `mujoco.MjSpec` into HAC's `ant_reacher.xml` (Levy et al., `ant_environments/ant_reacher_2_levels`):
  - option: timestep 0.02, RK4, MuJoCo's default solver settings (Newton, 100 iterations). brax's copy
    sets `iterations=4`; HAC uses the defaults, so that is undone.
  - contacts as in HAC's MJCF: every ant geom has contype 1 / conaffinity 0 and margin 0.01, so every
    body part (torso sphere and the 12 leg capsules) collides with the floor and the walls but not with
    itself. brax's copy instead disables all ant geoms and adds four zero-mass foot spheres as the only
    colliders; those feet are deleted here.
  - motors: gear 16 on all 8 (brax: 150), ctrlrange [-1, 1].
  - walls: four static boxes, centre height 0.4, half-height 0.4, contype = conaffinity = 1. The walls
    at x = +-12 have half-sizes (0.25, 12, 0.4) as SPEC says; the walls at y = +-12 use HAC's
    (12.25, 0.25, 0.4), which only closes the outer corner notches (outside the 11.75 m arena).
  - HAC's mocap goal markers are left out (they are visual only).
MJX compatibility: every collision pair here (plane-sphere, plane-capsule, sphere-box, capsule-box) has
an MJX collision function, and RK4 and the pyramidal cone are supported, so nothing else had to change.
One known MJX difference remains: MJX picks a fixed tangent frame for plane contacts where MuJoCo's C
code aligns it with the capsule axis, so the 4-edge friction pyramid is rotated and sliding contacts
give slightly different friction forces (`tests/test_ant.py` measures the resulting gap; an elliptic
cone removes it but makes MJX about 4x slower and compile about 5x longer on a CPU).

Physics (`PHYSICS`, `EnvConfig.physics`). "thesis" is the model above. "fast" keeps the task (bodies, masses,
joints, gear, the walls' inner faces, goal spaces, 0.3 s per action) and simulates it more cheaply, each setting
chosen by measurement (experiments/ant_fidelity.py, docs/results/ant_fidelity.md):
  - semi-implicit Euler (eulerdamp off) at 0.012 s x 25 substeps, the contact / joint-limit solref time constant
    set to 0.04 s: the thesis's effective softness (MuJoCo's refsafe raises its default 0.02 to 2 x 0.02 s); at the
    thesis's 0.02 s Euler moves the torso ~18% off the RK4 model per action and its trot reaches 8-10 points
    fewer goals, at 0.015 s x 20 ~16% in MJX (over the 15% target), at 0.012 s ~13%; at 0.01 s with the default
    solref the contacts get stiffer than the thesis's;
  - Newton 3 iterations, line search 4 (1 iteration: ~39% off per action; 3 is within 1 point of converged);
  - only the torso and the 4 ankle capsules touch the floor and the walls (with RK4 this alone changes nothing
    measurable: 0.0% per action), the walls are planes at the boxes' inner faces, and MJX keeps the 8 deepest
    contacts (`max_contact_points`; at most 4 are ever active on thesis trajectories).

Task. obs = qpos (15) ++ qvel (14). One action = `frame_skip` (thesis 15, fast 25) `mjx.step` calls (0.3 s).
End goal = torso (x, y, z); subgoal = [x, y, min(z, 1), clip(vx, +-3), clip(vy, +-3)]. Test end goals are drawn
from the training goal space, as in HAC's ant reacher (its `goal_space_test` equals `goal_space_train`).
Modes (a `ModeTable`): `torque_sign` and `leg_sign` multiply the action by a per-motor sign; with symmetric
ctrlrange this is the same as negating the actuator gear, and it keeps the mjx.Model untouched. `mass_scale`,
`friction` and `gravity` change the model: each mode's MuJoCo model is edited on the host and `mj_setConst`
recomputes what depends on it (subtree masses, inverse weights, actuator acc0); the mjx.Model leaves that
differ from the base model in some mode ride in `AntParams` and replace the base leaves inside `step` (a
traced swap: no recompile, and MJX's static fields never pass through vmap).
"""

from __future__ import annotations

import contextlib
import copy
import functools
import importlib.util
import pathlib
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from cohac_jax.envs.base import Box, Env
from cohac_jax.envs.mode_table import PARAMS, ModeTable

# HAC's start pose: torso at 0.55 m, upright, legs bent (hip, ankle) x 4 in actuator-joint order.
INIT_Z = 0.55
INIT_QUAT = (1.0, 0.0, 0.0, 0.0)
INIT_JOINTS = (0.0, 1.0, 0.0, -1.0, 0.0, -1.0, 0.0, 1.0)
START_RANGE = 9.5  # start x, y ~ U[-9.5, 9.5]
MIN_START_GOAL_DIST = 8.0  # starts closer than this (xy) to the goal are resampled

WALL_POS = 12.0
WALL_HALF_HEIGHT = 0.4
# name -> (centre, half-sizes), as in HAC's ant_reacher.xml
WALLS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "east_wall": ((WALL_POS, 0.0, WALL_HALF_HEIGHT), (0.25, 12.0, WALL_HALF_HEIGHT)),
    "north_wall": ((0.0, WALL_POS, WALL_HALF_HEIGHT), (12.25, 0.25, WALL_HALF_HEIGHT)),
    "west_wall": ((-WALL_POS, 0.0, WALL_HALF_HEIGHT), (0.25, 12.0, WALL_HALF_HEIGHT)),
    "south_wall": ((0.0, -WALL_POS, WALL_HALF_HEIGHT), (12.25, 0.25, WALL_HALF_HEIGHT)),
}

N_QPOS, N_QVEL, N_ACT = 15, 14, 8


def _brax_ant_path() -> str:
    """brax's ant asset (the gym/MuJoCo ant plus brax's foot colliders), found without importing brax."""
    spec = importlib.util.find_spec("brax")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("ant_reacher: the 'brax' package (which ships the ant asset) is not installed")
    path = pathlib.Path(next(iter(spec.submodule_search_locations))) / "envs" / "assets" / "ant.xml"
    if not path.is_file():
        raise RuntimeError(f"ant_reacher: brax's ant asset is missing at {path}")
    return str(path)


@dataclass(frozen=True)
class Physics:
    """How the ant reacher is simulated. The task is the same under every setting: bodies, masses, joints, gear,
    the arena's walls at +-12 (inner faces at +-11.75), goal spaces and the 0.3 s control period per action
    (`timestep * frame_skip`)."""

    integrator: str = "rk4"  # rk4 | euler (semi-implicit, joint damping explicit: MuJoCo's eulerdamp off)
    timestep: float = 0.02
    frame_skip: int = 15
    iterations: int = 100  # Newton solver iterations (MuJoCo's default)
    ls_iterations: int = 50
    # solref time constant of contacts and joint limits; None: MuJoCo's default 0.02, which its `refsafe` raises to
    # 2 x timestep (0.04 at the thesis's 0.02 s step): a smaller timestep keeps the thesis's contact softness only
    # if this is set to 0.04
    timeconst: float | None = None
    colliders: str = "all"  # all: every ant geom touches floor and walls | ankles: the torso and 4 ankle capsules
    walls: str = "boxes"  # boxes: HAC's four boxes | planes: planes at their inner faces (x, y = +-11.75)
    # MJX only (MuJoCo's C engine ignores it): keep the k deepest of the candidate contacts (MJX otherwise solves for
    # every candidate pair's contacts, touching or not: 45 with ankles + planes); None: all
    max_contact_points: int | None = None


CONTROL_PERIOD = 0.3  # s per agent action
ANKLE_GEOMS = ("left_ankle_geom", "right_ankle_geom", "third_ankle_geom", "fourth_ankle_geom")
PHYSICS: dict[str, Physics] = {
    "thesis": Physics(),
    # chosen by measurement, docs/results/ant_fidelity.md (experiments/ant_fidelity.py)
    "fast": Physics(
        integrator="euler",
        timestep=0.012,
        frame_skip=25,
        iterations=3,
        ls_iterations=4,
        timeconst=0.04,
        colliders="ankles",
        walls="planes",
        max_contact_points=8,
    ),
}


@functools.lru_cache(maxsize=8)
def build_mj_model(timestep: float = 0.02, gear: float = 16.0, physics: str = "thesis") -> mujoco.MjModel:
    """HAC's ant reacher as a MuJoCo C model simulated as `PHYSICS[physics]` says, at `timestep` (cached: treat the
    returned model as read-only)."""
    p = PHYSICS[physics]
    spec = mujoco.MjSpec.from_file(_brax_ant_path())
    spec.option.timestep = timestep
    spec.option.iterations = p.iterations  # thesis: MuJoCo's default, as HAC; brax's copy sets 4
    spec.option.ls_iterations = p.ls_iterations
    if p.integrator == "rk4":
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_RK4
    else:
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
        spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    for g in list(spec.geoms):
        if g.name.endswith("_foot_geom"):  # brax-only zero-mass colliders
            spec.delete(g)
    # contype bit 1: touches the floor; bit 2: touches the walls. No ant geom has a conaffinity: no self-contact.
    for g in spec.geoms:
        g.margin = 0.01
        if p.timeconst is not None:
            g.solref = [p.timeconst, 1.0]
        if g.name == "floor":
            g.contype, g.conaffinity = 1, 1
        else:
            collides = p.colliders == "all" or g.name == "torso_geom" or g.name in ANKLE_GEOMS
            g.contype, g.conaffinity = (1 if collides else 0), 0
    if p.timeconst is not None:
        for j in spec.joints:
            j.solref_limit = [p.timeconst, 1.0]
    for a in spec.actuators:
        a.gear[0] = gear
        a.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        a.ctrlrange = [-1.0, 1.0]
    for name, (pos, size) in WALLS.items():
        if p.walls == "boxes":
            body = spec.worldbody.add_body(name=name, pos=list(pos))
            body.add_geom(
                name=f"{name}_geom",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=list(size),
                contype=1,
                conaffinity=1,
                margin=0.01,
                rgba=[0.4, 0.4, 0.4, 1.0],
            )
        else:  # a plane at the box's inner face, its normal into the arena (planes of the world never collide)
            axis = 0 if size[0] < size[1] else 1  # the wall's thin side
            normal = [0.0, 0.0, 0.0]
            normal[axis] = -float(np.sign(pos[axis]))
            face = list(pos)
            face[axis] = pos[axis] + normal[axis] * size[axis]
            face[2] = 0.0
            spec.worldbody.add_geom(
                name=f"{name}_geom",
                type=mujoco.mjtGeom.mjGEOM_PLANE,
                size=[WALL_POS, WALL_HALF_HEIGHT, 0.05],
                pos=face,
                zaxis=normal,
                contype=1,
                conaffinity=1,
                margin=0.01,
                rgba=[0.4, 0.4, 0.4, 1.0],
            )
    if p.max_contact_points is not None:
        # MJX reads a numeric at `numeric_data[id]`, not at its address (mujoco-mjx 4.2.0): brax's custom numerics
        # (parameters of brax's own pipelines, unused here) must go for ours to be read
        for n in list(spec.numerics):
            spec.delete(n)
        spec.add_numeric(name="max_contact_points", data=[float(p.max_contact_points)])
    model = spec.compile()
    if (model.nq, model.nv, model.nu) != (N_QPOS, N_QVEL, N_ACT):
        raise RuntimeError(f"ant_reacher: unexpected model sizes nq={model.nq} nv={model.nv} nu={model.nu}")
    return model


@functools.lru_cache(maxsize=8)
def build_mjx_model(timestep: float = 0.02, gear: float = 16.0, physics: str = "thesis") -> mjx.Model:
    """The MJX copy of `build_mj_model`, built once per setting on first use (not at import)."""
    with top_level():
        return mjx.put_model(build_mj_model(timestep, gear, physics), impl="jax")


def top_level():
    """Evaluate as at the top level, whatever trace the first use of a cached model happens in: eagerly (the
    cache must hold concrete arrays, not tracers) and with no context mesh. Arrays made eagerly inside a
    `pmap` (a shard_map since JAX 0.8) carry that pmap's mesh in their aval, and a later pmap under another
    axis name (Brax's training loop, 'i', after its `pmap(env.reset)`) then refuses them."""
    stack = contextlib.ExitStack()
    stack.enter_context(jax.ensure_compile_time_eval())
    stack.enter_context(jax.sharding.use_abstract_mesh(jax.sharding.AbstractMesh((), ())))
    return stack


@struct.dataclass
class AntParams:
    action_sign: jax.Array  # (8,) per-motor sign applied to the clipped action
    model_fields: tuple[jax.Array, ...] = ()  # mjx.Model leaves this mode swaps in (see `mode_model_leaves`)
    model_leaf_index: tuple[int, ...] = struct.field(pytree_node=False, default=())  # their leaf positions


def actuator_legs(model: mujoco.MjModel) -> np.ndarray:
    """Leg (0 to 3) of each actuator: hip_k and ankle_k drive leg k (`mode_table.LEGS`)."""
    return np.asarray([int(model.joint(model.actuator_trnid[i, 0]).name.split("_")[-1]) - 1 for i in range(model.nu)])


def edit_model(model: mujoco.MjModel, mass_scale: float, friction: float, gravity: float) -> mujoco.MjModel:
    """A copy of `model` with one mode's physics, its derived constants recomputed (mj_setConst)."""
    m = copy.deepcopy(model)
    ant = m.body_rootid == m.body("torso").id  # the ant's bodies (walls and world are static)
    m.body_mass[ant] *= mass_scale
    m.body_inertia[ant] *= mass_scale  # a uniform density change: inertia scales with the mass
    m.geom_friction[:, 0] = friction  # a contact takes the larger of its two geoms' friction: every geom gets it
    m.opt.gravity[:] = (0.0, 0.0, -gravity)
    mujoco.mj_setConst(m, mujoco.MjData(m))
    return m


MODEL_PARAMS = ("mass_scale", "friction", "gravity")  # the parameters that edit the model (the rest: signs)


@functools.lru_cache(maxsize=32)
def mode_model_leaves(
    timestep: float, gear: float, table: ModeTable, physics: str = "thesis"
) -> tuple[tuple[int, ...], tuple[np.ndarray, ...]]:
    """(leaf positions, leaves stacked over modes) of the mjx.Model leaves that some mode of `table` changes;
    empty for a table that keeps the model's physics in every mode (every named set: programs unchanged)."""
    defaults = tuple(PARAMS["ant_reacher"][k].default for k in MODEL_PARAMS)
    per_mode = list(zip(*(table.column(k) for k in MODEL_PARAMS), strict=True))
    if all(v == defaults for v in per_mode):
        return (), ()
    base_leaves, treedef = jax.tree_util.tree_flatten(build_mjx_model(timestep, gear, physics))
    base_leaves = [np.asarray(x) for x in base_leaves]
    stacked = []
    for values in per_mode:
        if values == defaults:
            stacked.append(base_leaves)
            continue
        with top_level():  # may run inside a trace: concrete arrays, not tracers
            model = mjx.put_model(edit_model(build_mj_model(timestep, gear, physics), *values), impl="jax")
        leaves, td = jax.tree_util.tree_flatten(model)
        if td != treedef:  # a static (non-array) field changed: one program cannot swap it
            raise RuntimeError(f"ant_reacher: mode {values} of {MODEL_PARAMS} changes a static MJX field")
        stacked.append([np.asarray(x) for x in leaves])
    index = tuple(j for j in range(len(base_leaves)) if any(not np.array_equal(m[j], base_leaves[j]) for m in stacked))
    return index, tuple(np.stack([m[j] for m in stacked]) for j in index)


@dataclass(frozen=True)
class AntReacher(Env):
    max_actions: int = 1000  # thesis; original HAC used 500
    frame_skip: int | None = None  # mjx.step calls per action; None: the physics' own (thesis 15)
    timestep: float | None = None  # None: the physics' own (thesis 0.02 s)
    gear: float = 16.0
    physics: str = "thesis"  # a key of `PHYSICS`
    name: str = "ant_reacher"
    action_space: Box = Box((-1.0,) * N_ACT, (1.0,) * N_ACT)
    subgoal_space: Box = Box((-11.75, -11.75, 0.0, -3.0, -3.0), (11.75, 11.75, 1.0, 3.0, 3.0))
    end_goal_space: Box = Box((-9.5, -9.5, 0.45), (9.5, 9.5, 0.55))
    end_goal_thresholds: tuple[float, ...] = (0.5, 0.5, 0.2)
    subgoal_thresholds: tuple[float, ...] = (0.5, 0.5, 0.2, 0.5, 0.5)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.physics not in PHYSICS:
            raise ValueError(f"ant_reacher: physics '{self.physics}' is not one of {list(PHYSICS)}")
        p = PHYSICS[self.physics]
        if self.frame_skip is None:
            object.__setattr__(self, "frame_skip", p.frame_skip)
        if self.timestep is None:
            object.__setattr__(self, "timestep", p.timestep)

    # --- model ----------------------------------------------------------------------------
    @property
    def mj_model(self) -> mujoco.MjModel:
        return build_mj_model(self.timestep, self.gear, self.physics)

    @property
    def mjx_model(self) -> mjx.Model:
        return build_mjx_model(self.timestep, self.gear, self.physics)

    @property
    def obs_dim(self) -> int:
        return N_QPOS + N_QVEL

    @property
    def action_response_rows(self) -> tuple[int, ...]:
        # qvel (obs rows 15-28): the joint torques move the velocities within an action; qpos follows through them
        return tuple(range(N_QPOS, N_QPOS + N_QVEL))

    # --- modes ----------------------------------------------------------------------------
    def build_mode_table(self, table: ModeTable) -> AntParams:
        sign = np.asarray(table.column("torque_sign"), np.float32)[:, None]
        leg_sign = np.asarray(table.column("leg_sign"), np.float32)[:, actuator_legs(self.mj_model)]
        index, fields = mode_model_leaves(self.timestep, self.gear, table, self.physics)
        return AntParams(
            action_sign=jnp.asarray(sign * leg_sign, jnp.float32),
            model_fields=tuple(jnp.asarray(f) for f in fields),
            model_leaf_index=index,
        )

    def model_of(self, params: AntParams) -> mjx.Model:
        """One mode's mjx.Model: the base model with the mode's swapped leaves (traced under vmap)."""
        if not params.model_leaf_index:
            return self.mjx_model
        leaves, treedef = jax.tree_util.tree_flatten(self.mjx_model)
        for j, v in zip(params.model_leaf_index, params.model_fields, strict=True):
            leaves[j] = v
        return jax.tree_util.tree_unflatten(treedef, leaves)

    # --- dynamics -------------------------------------------------------------------------
    def make_state(self, qpos: jax.Array, qvel: jax.Array, params: AntParams | None = None) -> mjx.Data:
        """An mjx.Data at (qpos, qvel) with all derived quantities computed (mjx.forward), in `params`'s mode."""
        m = self.mjx_model if params is None else self.model_of(params)
        d = mjx.make_data(m, impl="jax")
        d = d.replace(qpos=jnp.asarray(qpos, d.qpos.dtype), qvel=jnp.asarray(qvel, d.qvel.dtype))
        return mjx.forward(m, d)

    def reset(self, params: AntParams, key: jax.Array, goal: jax.Array | None = None) -> mjx.Data:
        k_xy, k_retry = jax.random.split(key)
        draw = lambda k: jax.random.uniform(k, (2,), jnp.float32, -START_RANGE, START_RANGE)
        xy = draw(k_xy)
        if goal is not None:
            goal_xy = jnp.asarray(goal, jnp.float32)[:2]
            # rejection sampling; acceptance is >= 44% for any goal (goal at the centre), so few rounds
            too_close = lambda c: jnp.sum((c[0] - goal_xy) ** 2) <= MIN_START_GOAL_DIST**2

            def redraw(c):
                k, sub = jax.random.split(c[1])
                return draw(sub), k

            xy, _ = jax.lax.while_loop(too_close, redraw, (xy, k_retry))
        qpos = jnp.concatenate([xy, jnp.array((INIT_Z, *INIT_QUAT, *INIT_JOINTS), jnp.float32)])
        return self.make_state(qpos, jnp.zeros((N_QVEL,), jnp.float32), params)

    def step(self, params: AntParams, state: mjx.Data, action: jax.Array) -> mjx.Data:
        m = self.model_of(params)
        ctrl = params.action_sign * jnp.clip(action, -1.0, 1.0)
        d = state.replace(ctrl=ctrl.astype(state.ctrl.dtype))
        d, _ = jax.lax.scan(lambda d, _: (mjx.step(m, d), None), d, None, length=self.frame_skip)
        return d

    def observe(self, state: mjx.Data) -> jax.Array:
        return jnp.concatenate([state.qpos, state.qvel], axis=-1).astype(jnp.float32)

    # --- goals ----------------------------------------------------------------------------
    def project_end_goal(self, obs: jax.Array) -> jax.Array:
        return obs[..., :3]

    def project_subgoal(self, obs: jax.Array) -> jax.Array:
        z = jnp.minimum(obs[..., 2:3], 1.0)
        v_xy = jnp.clip(obs[..., N_QPOS : N_QPOS + 2], -3.0, 3.0)  # qvel[0:2]: world-frame torso velocity
        return jnp.concatenate([obs[..., :2], z, v_xy], axis=-1)

    def test_end_goal(self, key: jax.Array) -> jax.Array:
        # HAC's ant reacher tests on goals drawn from the same space it trains on
        return self.sample_end_goal(key)

    def dense_reward(self, obs: jax.Array, action: jax.Array, goal: jax.Array) -> jax.Array:
        return -jnp.linalg.norm(self.project_end_goal(obs) - goal, axis=-1)
