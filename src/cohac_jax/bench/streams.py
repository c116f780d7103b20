"""The detector benchmark's streams (`bench.detector`): primitive transitions from a behaviour policy, cached on disk.

A *stream* is what a detector sees during training: primitive transitions (obs, action, next_obs) with
episode ends and the true mode, from a behaviour policy, in the protocol's shape (episodes of their real
lengths, the mode changing every `switch_every` episodes, `blocks` mode blocks). Policies:

  random    uniform random actions (every episode runs its whole budget); the ant's are rolled out with
            MuJoCo's C engine on the env's model (`bench.ant_streams`);
  scripted  the pendulum's energy-shaping + PD controller (it knows the mode, like a trained CoHAC module),
            with HAC's level-0 exploration (Gaussian noise 0.1 x half range, a random action with prob 0.2);
            the ant's: a trot steered toward the goal, with the same exploration (`bench.ant_streams.gait_action`;
            it knows the mode: the command is the mode's sign x the gait, so it walks to its goal in every mode);
  trained   rollouts of a trained agent's level stack from a results directory's newest checkpoint
            (`--policy DIR`), with its training exploration; the moduled level uses module min(mode, M - 1).

Streams are generated once per (spec, seed) and cached on disk (`cache_dir`, one file per `StreamSpec.key()`
and seed), so settings are compared on the same transitions.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from cohac_jax.config import ConfigError, HacConfig, _fail, _int
from cohac_jax.detector.config import DetectorConfig
from cohac_jax.envs import make_env
from cohac_jax.envs.base import drift_params, mode_params, within
from cohac_jax.envs.modes import drift_step, mode_schedule, nearest_mode

POLICIES = ("random", "scripted", "trained")
PAD = 10_000  # stream lengths are padded to a multiple of this
STREAM_VERSION = 2  # bump when stream generation changes: old cache files are then ignored


def _parse_table(text: str, body: str) -> tuple[tuple[str, tuple], ...]:
    """'length=0.5,1.0;mass=1,2' (or 'length=[0.5,1.0]') -> ((param, values), ...); the values are checked by
    `EnvConfig` (`envs/mode_table.py`), which names the parameter."""
    out = []
    for item in body.split(";"):
        k, eq, v = item.partition("=")
        try:
            vals = json.loads(v) if v.strip().startswith("[") else [json.loads(x) for x in v.split(",")]
        except json.JSONDecodeError:
            vals = None
        if not eq or not k.strip() or not isinstance(vals, list) or not vals:
            raise ConfigError(
                f"stream '{text}': '{item}' is not PARAM=V1,V2,... (one value per mode, e.g. length=0.5,1.0)"
            )
        out.append((k.strip(), tuple(tuple(x) if isinstance(x, list) else x for x in vals)))
    return tuple(out)


@dataclass(frozen=True)
class StreamSpec:
    """One stream family; a seed picks one stream of it."""

    env: str = "pendulum"
    modes: str = "torque_sign"
    policy: str = "random"
    switch_every: int | None = None  # None: enough episodes for ~2 x 10^4 steps per block (see `episodes_per_block`)
    blocks: int = 6
    schedule: str | None = None  # None: cyclic for 2 modes, random for more
    policy_dir: str | None = None  # results directory of the trained policy
    max_actions: int | None = None  # episode budget (None: the env's, 1000; a trained policy: its own)
    # a user's mode table (envs/mode_table.py), ((param, (one value per mode)), ...), in place of the named set
    # `modes` (then "custom"); hashable so a spec stays a value
    mode_table: tuple[tuple[str, tuple], ...] | None = None
    physics: str = "thesis"  # how the env is simulated (`EnvConfig.physics`: the ant's "fast" model)
    # beyond the thesis: the mode switches at primitive steps, inside episodes, after a geometric number of valid
    # steps with this mean (the order cyclic or random as `order`); None: between episodes, every
    # `episodes_per_block()` episodes. The pendulum's random and scripted streams only.
    switch_steps: int | None = None
    # beyond the thesis: the physics drift through the table's modes at every valid step (`EnvConfig.drift`,
    # "linear" or "random_walk", with `drift_steps`); the stream's mode is then the nearest one and `position`
    # records where the drift stood. The pendulum's random and scripted streams only.
    drift: str | None = None
    drift_steps: int | None = None

    def __post_init__(self) -> None:
        from cohac_jax.config import EnvConfig
        from cohac_jax.envs.mode_table import CUSTOM

        if self.mode_table is not None:
            object.__setattr__(self, "modes", CUSTOM)
        if (self.drift is None) != (self.drift_steps is None):
            _fail(
                "StreamSpec",
                "drift_steps",
                self.drift_steps,
                f"given with drift and only then (drift = {self.drift!r})",
            )
        if self.drift is not None:
            if self.switch_steps is not None:
                _fail("StreamSpec", "switch_steps", self.switch_steps, "None with a drift")
            if self.policy not in ("random", "scripted"):
                _fail("StreamSpec", "drift", self.drift, "None for a trained stream (the pendulum's random / scripted)")
            # the drift's own checks (a known kind, two or more modes, no sign varying, the pendulum)
            EnvConfig(**self._env_fields(), drift=self.drift, drift_steps=self.drift_steps)
        EnvConfig(**self._env_fields())  # validates env and mode set / table (errors name the field)
        if self.policy not in POLICIES:
            _fail("StreamSpec", "policy", self.policy, f"one of {list(POLICIES)}")
        if self.policy == "trained" and not self.policy_dir:
            _fail("StreamSpec", "policy_dir", self.policy_dir, "a results directory (--policy DIR) for 'trained'")
        if self.switch_every is not None:
            _int(self, "switch_every", 1)
        _int(self, "blocks", 2)
        if self.max_actions is not None:
            _int(self, "max_actions", 1, 100_000)
        if self.switch_steps is not None:
            _int(self, "switch_steps", 2, 10_000_000)
            if self.env != "pendulum" or self.policy not in ("random", "scripted"):
                _fail(
                    "StreamSpec",
                    "switch_steps",
                    self.switch_steps,
                    f"None for a {self.env} {self.policy} stream (switches inside episodes: the pendulum's random "
                    "and scripted streams)",
                )

    def _env_fields(self) -> dict[str, Any]:
        if self.mode_table is None:
            return dict(name=self.env, modes=self.modes, physics=self.physics)
        return dict(name=self.env, mode_table=dict(self.mode_table), physics=self.physics)

    @classmethod
    def parse(cls, text: str, policy_dir: str | None = None, **kw: Any) -> StreamSpec:
        """'pendulum/torque_sign:scripted' -> a spec of a named mode set; 'pendulum/length=0.5,1.0:scripted' (or
        'length=[0.5,1.0]'; several parameters joined by ';', e.g. 'length=0.5,1.0;mass=1,2') -> one of a user's
        mode table, one value per mode (`envs/mode_table.py`'s parameters)."""
        try:
            where, policy = text.split(":")
            env, modes = where.split("/")
        except ValueError:
            raise ConfigError(
                f"stream '{text}': expected ENV/MODES:POLICY, e.g. pendulum/torque_sign:scripted or "
                "pendulum/length=0.5,1.0:scripted"
            ) from None
        pd = policy_dir if policy == "trained" else None
        if "=" not in modes:
            return cls(env=env, modes=modes, policy=policy, policy_dir=pd, **kw)
        return cls(env=env, policy=policy, policy_dir=pd, mode_table=_parse_table(text, modes), **kw)

    @property
    def modes_label(self) -> str:
        """The named set, or the user's table as written on the command line ('length=0.5,1')."""
        if self.mode_table is None:
            return self.modes
        return ";".join(f"{k}=" + ",".join(json.dumps(v) for v in vals) for k, vals in self.mode_table)

    @property
    def mode_set(self) -> str | Any:
        """What `Env.mode_table` / `Env.table_of` take: the named set, or the validated user table."""
        from cohac_jax.config import EnvConfig

        return self.modes if self.mode_table is None else EnvConfig(**self._env_fields()).table

    @property
    def name(self) -> str:
        physics = "" if self.physics == "thesis" else f" ({self.physics} physics)"
        steps = "" if self.switch_steps is None else f" (switch every ~{self.switch_steps} steps)"
        drift = "" if self.drift is None else f" ({self.drift} drift, {self.drift_steps} steps)"
        return f"{self.env}/{self.modes_label}:{self.policy}{physics}{steps}{drift}"

    @property
    def n_modes(self) -> int:
        from cohac_jax.config import EnvConfig

        return EnvConfig(**self._env_fields()).n_modes

    @property
    def order(self) -> str:
        return self.schedule or ("cyclic" if self.n_modes <= 2 else "random")

    def episodes_per_block(self) -> int:
        if self.switch_every is not None:
            return self.switch_every
        # random actions run whole 1000-step episodes; a competent policy's last a few hundred steps
        return {"random": 20, "scripted": 60, "trained": 60}[self.policy]

    def key(self) -> str:
        d = dataclasses.asdict(self)
        if self.mode_table is None:
            d.pop("mode_table")  # the named sets' keys are as before mode tables existed
        if self.physics == "thesis":
            d.pop("physics")  # so are the thesis model's
        if self.switch_steps is None:
            d.pop("switch_steps")  # and those of switches between episodes
        if self.drift is None:
            d.pop("drift"), d.pop("drift_steps")  # and those without a drift
        d.update(version=STREAM_VERSION, switch_every=self.episodes_per_block(), schedule=self.order)
        if self.env == "ant_reacher" and self.policy == "random":
            d["engine"] = "mujoco-c"  # `bench.ant_streams` (the pendulum's keys are unchanged)
        if self.env == "ant_reacher" and self.policy == "scripted":
            d["engine"] = "mujoco-c"
            # `bench.ant_streams.gait_action`: rename when the gait changes (trot-1: the earlier mode-blind gait)
            d["script"] = "trot-2-mode-aware"
        if self.policy_dir:  # the policy is the newest checkpoint: name it by its config and step
            d["policy_dir"] = _policy_id(self.policy_dir)
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


@dataclass
class Stream:
    """Flat per-seed streams padded to one length: leaves (seeds, steps, ...)."""

    obs: np.ndarray
    action: np.ndarray
    next_obs: np.ndarray
    valid: np.ndarray  # bool: a real step (False: padding)
    end: np.ndarray  # bool: the last step of an episode
    mode: np.ndarray  # int32: the true mode (-1 on padding)
    seeds: tuple[int, ...]
    position: np.ndarray | None = None  # float32: a drift's position (NaN on padding); None without a drift


def _scripted_action(params, obs, key, noise: float = 0.1, random_prob: float = 0.2):
    """Energy shaping toward the upright rest energy + gravity-compensated PD near the top (as in
    experiments/pendulum_physics_check.py, gains of its 1 kg case, scaled with the mass), then HAC's
    level-0 exploration. Knows the mode's physics, like a trained module of that mode."""
    dt = 0.02
    th, w = jnp.arctan2(obs[1], obs[0]), obs[2]
    inertia = params.mass * params.length**2
    mgl = params.mass * params.gravity * params.length
    w_mid = w + 0.5 * dt * (mgl * jnp.sin(th) - params.damping * w) / inertia
    e_err = 0.5 * inertia * w**2 + mgl * (jnp.cos(th) - 1.0)
    u_swing = -5.0 / params.mass * e_err * w_mid + params.damping * w_mid
    kp, kd = inertia * 100.0, 2.0 * inertia * 0.8 * 10.0
    u_pd = -mgl * jnp.sin(th) - kp * th - (kd - params.damping) * w
    u = jnp.where(jnp.abs(th) < 0.5, u_pd, u_swing) * params.torque_sign
    k1, k2, k3 = jax.random.split(key, 3)
    u = u + noise * 2.0 * jax.random.normal(k1)
    u = jnp.where(jax.random.uniform(k2) < random_prob, jax.random.uniform(k3, (), minval=-2.0, maxval=2.0), u)
    return jnp.clip(u, -2.0, 2.0)[None]


def _act_and_step(env, policy: str, params, state, goal, key):
    """One primitive step of a random or scripted stream: (obs, action, next state, next obs, goal reached)."""
    obs = env.observe(state)
    a = env.action_space.sample(key) if policy == "random" else _scripted_action(params, obs, key)
    nxt = env.step(params, state, a)
    o2 = env.observe(nxt)
    thr = jnp.asarray(env.end_goal_thresholds, jnp.float32)
    return obs, a, nxt, o2, within(env.project_end_goal(o2), goal, thr)


@partial(jax.jit, static_argnums=(0, 1))
def _rollouts(env, policy: str, table, modes: jax.Array, key: jax.Array):
    """One seed's episodes with a random or scripted policy: leaves (episodes, max_actions, ...)."""
    T = env.max_actions

    def episode(mode, k):
        params = mode_params(table, mode)
        kg, kr, ks = jax.random.split(k, 3)
        goal = env.sample_end_goal(kg)
        state = env.reset(params, kr, goal)

        def step(carry, kt):
            state, done = carry
            obs, a, nxt, o2, hit = _act_and_step(env, policy, params, state, goal, kt)
            return (nxt, done | hit), (obs, a, o2, ~done, hit & ~done)

        _, out = jax.lax.scan(step, (state, jnp.zeros((), bool)), jax.random.split(ks, T))
        return out

    return jax.vmap(episode)(modes, jax.random.split(key, modes.shape[0]))


@partial(jax.jit, static_argnums=(0, 1, 3, 4, 5))
def _rollouts_step_switch(env, policy: str, table, n_modes: int, order: str, n_episodes: int, mean: float, key):
    """`_rollouts` with the mode switching at primitive steps (`StreamSpec.switch_steps`): one seed's episodes in
    order, carrying the mode and the valid steps left to the next switch (geometric, mean `mean`) across episode
    ends. Leaves (episodes, max_actions, ...), plus each step's mode."""
    T, p = env.max_actions, 1.0 / mean

    def draw(k):  # valid steps to the next switch, >= 1 (geometric with success probability 1 / mean)
        return jnp.maximum(1, jnp.ceil(jnp.log1p(-jax.random.uniform(k)) / jnp.log1p(-p))).astype(jnp.int32)

    def next_mode(mode, k):
        if order == "cyclic" or n_modes == 1:
            return (mode + 1) % n_modes
        return (mode + jax.random.randint(k, (), 1, n_modes)) % n_modes  # another mode, uniformly

    def episode(carry, k):
        mode, left = carry
        kg, kr, ks = jax.random.split(k, 3)
        goal = env.sample_end_goal(kg)
        state = env.reset(mode_params(table, mode), kr, goal)

        def step(c, kt):
            state, done, mode, left = c
            k_sw, k_draw, k_act = jax.random.split(kt, 3)
            switch = (left <= 0) & ~done
            mode = jnp.where(switch, next_mode(mode, k_sw), mode)
            left = jnp.where(switch, draw(k_draw), left)
            obs, a, nxt, o2, hit = _act_and_step(env, policy, mode_params(table, mode), state, goal, k_act)
            left = left - (~done).astype(jnp.int32)
            return (nxt, done | hit, mode, left), (obs, a, o2, ~done, mode)

        init = (state, jnp.zeros((), bool), mode, left)
        (_, _, mode, left), out = jax.lax.scan(step, init, jax.random.split(ks, T))
        return (mode, left), out

    k0, keys = jax.random.split(key)
    carry = (jnp.zeros((), jnp.int32), draw(k0))
    return jax.lax.scan(episode, carry, jax.random.split(keys, n_episodes))[1]


@partial(jax.jit, static_argnums=(0, 1, 3, 4, 5, 6))
def _rollouts_drift(env, policy: str, table, n_modes: int, drift: str, drift_steps: int, n_episodes: int, key):
    """`_rollouts` with the physics drifting at every valid step (`StreamSpec.drift`): one seed's episodes in
    order, the position and the step count carried across episode ends (`envs.modes.drift_step`, as training
    moves them). Leaves (episodes, max_actions, ...), plus each step's position."""
    T = env.max_actions

    def episode(carry, k):
        pos, t = carry
        kg, kr, ks = jax.random.split(k, 3)
        goal = env.sample_end_goal(kg)
        state = env.reset(drift_params(table, pos), kr, goal)

        def step(c, kt):
            state, done, pos, t = c
            k_drift, k_act = jax.random.split(kt)
            obs, a, nxt, o2, hit = _act_and_step(env, policy, drift_params(table, pos), state, goal, k_act)
            moved = drift_step(k_drift, pos, t, n_modes, drift, drift_steps)
            live = ~done
            out = (obs, a, o2, live, pos)
            return (nxt, done | hit, jnp.where(live, moved, pos), t + live.astype(jnp.int32)), out

        init = (state, jnp.zeros((), bool), pos, t)
        (_, _, pos, t), out = jax.lax.scan(step, init, jax.random.split(ks, T))
        return (pos, t), out

    carry = (jnp.zeros((), jnp.float32), jnp.zeros((), jnp.int32))
    return jax.lax.scan(episode, carry, jax.random.split(key, n_episodes))[1]


def _policy_id(policy_dir: str) -> str:
    from cohac_jax.checkpoint import Checkpointer

    with open(os.path.join(policy_dir, "config.json")) as f:
        cfg = json.load(f)
    step = Checkpointer(os.path.join(policy_dir, "checkpoints")).latest()
    if step is None:
        raise ConfigError(f"--policy {policy_dir}: no checkpoint in {policy_dir}/checkpoints")
    return f"{hashlib.sha256(json.dumps(cfg, sort_keys=True).encode()).hexdigest()[:16]}@{step}"


def load_policy(policy_dir: str):
    """(agent, batched TrainState, config) of a results directory's newest checkpoint."""
    from cohac_jax.checkpoint import Checkpointer, fingerprint
    from cohac_jax.experiment import programs as protocol

    raw = _read_json(os.path.join(policy_dir, "config.json"))
    cfg = _config_from_dict(raw)
    agent = protocol.build_agent(cfg)
    like = protocol.init_state(agent, cfg)
    ck = Checkpointer(os.path.join(policy_dir, "checkpoints"))
    step = ck.latest()
    if step is None:
        raise ConfigError(f"--policy {policy_dir}: no checkpoint in {policy_dir}/checkpoints")
    # the file's own fingerprint: config fields added since it was written take their defaults here
    state, _ = ck.restore(step, like, fingerprint(raw))
    ck.close()
    return agent, state, cfg


def _config_from_dict(d: dict):
    """The ExperimentConfig a results directory's config.json was written from."""
    from cohac_jax.config import EnvConfig
    from cohac_jax.experiment.config import ExperimentConfig, ProtocolConfig

    sections = dict(env=EnvConfig, hac=HacConfig, detector=DetectorConfig, protocol=ProtocolConfig)
    return ExperimentConfig(
        **{k: cls(**d[k]) for k, cls in sections.items()},
        agent=d["agent"],
        seeds=tuple(d["seeds"]),
        moduled_level=d["moduled_level"],
        population=tuple(d["population"]),
    )


def _read_json(path: str) -> dict:
    if not os.path.exists(path):
        raise ConfigError(f"{path} not found: --policy must be a results directory of `cohac train`")
    with open(path) as f:
        return json.load(f)


@dataclass(frozen=True)
class _Recorder:
    """A `hac.acting.Tracker` that learns nothing: it hands the moduled level module min(mode, n_modules - 1) and
    records every primitive transition the episode loop shows it."""

    n_modules: int
    window: int  # = the episode budget (the loop never asks it to close a window: learn_tracker=False)
    od: int  # obs dim
    ad: int  # action dim

    def init(self, mode: jax.Array) -> dict:
        z = lambda d: jnp.zeros((self.window, d), jnp.float32)
        return dict(mode=mode, count=jnp.zeros((), jnp.int32), obs=z(self.od), action=z(self.ad), next_obs=z(self.od))

    def observe(self, s, obs, action, next_obs, valid=True, record=True):
        pos = jnp.where(valid, s["count"], self.window)
        put = lambda x, v: x.at[pos].set(v, mode="drop")
        return dict(
            mode=s["mode"],
            count=s["count"] + jnp.asarray(valid, jnp.int32),
            obs=put(s["obs"], obs),
            action=put(s["action"], action),
            next_obs=put(s["next_obs"], next_obs),
        )

    def window_full(self, s):
        return jnp.zeros((), bool)

    def update(self, s, key):
        return s

    def active(self, s):
        return jnp.minimum(s["mode"], self.n_modules - 1).astype(jnp.int32)

    def window_record(self, s):
        return {}


@partial(jax.jit, static_argnums=(0, 1, 2))
def _policy_rollouts(agent, rec: _Recorder, mode_set: str, agent_state, modes: jax.Array, keys: jax.Array):
    """Episodes of a batch of trained runs (leading axis runs), one mode per (run, episode): leaves
    (episodes, runs, max_actions, ...) plus each episode's length."""
    from cohac_jax.hac import acting

    table = agent.hac.env.mode_table(mode_set)

    def episode(_, x):
        m, k = x
        params = jax.vmap(lambda mi: mode_params(table, mi))(m)
        ts = jax.vmap(rec.init)(m)
        ep = acting.collect(
            agent.hac,
            agent_state,
            params,
            k,
            True,
            tracker=rec,
            tracker_state=ts,
            moduled_level=agent.wiring.moduled_level,
            learn_tracker=False,
        )
        return None, (ep.tracker["obs"], ep.tracker["action"], ep.tracker["next_obs"], ep.tracker["count"])

    return jax.lax.scan(episode, None, (modes.T, jnp.moveaxis(keys, 1, 0)))[1]


def _generate(spec: StreamSpec, seeds: list[int]) -> list[dict[str, np.ndarray]]:
    """Flat per-seed streams of `spec` (one dict of arrays per seed)."""
    E = spec.episodes_per_block() * spec.blocks
    modes = [
        np.asarray(mode_schedule(jax.random.PRNGKey(s + 7919), E, spec.episodes_per_block(), spec.n_modes, spec.order))
        for s in seeds
    ]
    out = []
    if spec.env == "ant_reacher" and spec.policy != "trained":  # MuJoCo's C engine: MJX is slow on a CPU
        from cohac_jax.bench import ant_streams

        env = make_env(spec.env, spec.max_actions, spec.physics)
        for s, m in zip(seeds, modes, strict=True):
            d = ant_streams.rollouts(env, spec.mode_set, m, s, spec.policy)
            d.pop("goal")  # not a stream field (the cache files keep their keys)
            out.append(d)
        return out
    if spec.drift is not None:  # the physics drift (the pendulum's random / scripted streams)
        env = make_env(spec.env, spec.max_actions, spec.physics)
        table = env.mode_table(spec.mode_set)
        for s in seeds:
            args = (env, spec.policy, table, spec.n_modes, spec.drift, spec.drift_steps, E, jax.random.PRNGKey(s))
            obs, a, o2, valid, pos = jax.device_get(_rollouts_drift(*args))
            end = np.arange(valid.shape[1])[None, :] == valid.sum(1)[:, None] - 1
            flat = lambda x: x.reshape(-1, x.shape[-1])
            keep = valid.reshape(-1)
            d = _flat(flat(obs), flat(a), flat(o2), keep, end.reshape(-1), np.asarray(nearest_mode(pos)).reshape(-1))
            out.append({**d, "position": pos.reshape(-1)[keep].astype(np.float32)})
        return out
    if spec.switch_steps is not None:  # switches inside episodes (the pendulum's random / scripted streams)
        env = make_env(spec.env, spec.max_actions, spec.physics)
        table = env.mode_table(spec.mode_set)
        for s in seeds:
            key = jax.random.PRNGKey(s)
            obs, a, o2, valid, mode = jax.device_get(
                _rollouts_step_switch(env, spec.policy, table, spec.n_modes, spec.order, E, spec.switch_steps, key)
            )
            end = np.arange(valid.shape[1])[None, :] == valid.sum(1)[:, None] - 1
            flat = lambda x: x.reshape(-1, x.shape[-1])
            out.append(_flat(flat(obs), flat(a), flat(o2), valid.reshape(-1), end.reshape(-1), mode.reshape(-1)))
        return out
    if spec.policy in ("random", "scripted"):
        env = make_env(spec.env, spec.max_actions, spec.physics)
        table = env.mode_table(spec.mode_set)
        for s, m in zip(seeds, modes, strict=True):
            obs, a, o2, valid, _ = jax.device_get(
                _rollouts(env, spec.policy, table, jnp.asarray(m), jax.random.PRNGKey(s))
            )
            end = np.arange(valid.shape[1])[None, :] == valid.sum(1)[:, None] - 1  # success or budget end
            keep = valid.reshape(-1)
            epmode = np.repeat(m, env.max_actions)
            out.append(
                _flat(
                    obs.reshape(-1, obs.shape[-1]),
                    a.reshape(-1, a.shape[-1]),
                    o2.reshape(-1, o2.shape[-1]),
                    keep,
                    end.reshape(-1),
                    epmode,
                )
            )
        return out
    agent, state, cfg = load_policy(spec.policy_dir)
    if agent.hac.env.name != spec.env:
        raise ConfigError(f"--policy {spec.policy_dir}: a {agent.hac.env.name} policy for a {spec.env} stream")
    T = agent.hac.env.max_actions
    n_mod = agent.hac.levels[agent.wiring.moduled_level].n_modules
    rec = _Recorder(n_mod, T, agent.hac.env.obs_dim, agent.hac.env.action_dim)
    runs = jax.tree_util.tree_leaves(state.agent)[0].shape[0]
    pick = np.asarray([s % runs for s in seeds])  # bench seed s follows the policy of run s mod runs
    agent_state = jax.tree_util.tree_map(lambda x: x[pick], state.agent)
    keys = jnp.stack([jax.random.split(jax.random.PRNGKey(s), E) for s in seeds])
    obs, a, o2, count = jax.device_get(
        _policy_rollouts(agent, rec, spec.mode_set, agent_state, jnp.asarray(np.stack(modes)), keys)
    )
    for j, m in enumerate(modes):
        valid = np.arange(T)[None, :] < count[:, j, None]  # (E, T)
        end = np.arange(T)[None, :] == count[:, j, None] - 1
        out.append(
            _flat(
                obs[:, j].reshape(-1, obs.shape[-1]),
                a[:, j].reshape(-1, a.shape[-1]),
                o2[:, j].reshape(-1, o2.shape[-1]),
                valid.reshape(-1),
                end.reshape(-1),
                np.repeat(m, T),
            )
        )
    return out


def _flat(obs, action, next_obs, keep, end, mode) -> dict[str, np.ndarray]:
    return dict(
        obs=obs[keep], action=action[keep], next_obs=next_obs[keep], end=end[keep], mode=mode[keep].astype(np.int32)
    )


def make_stream(
    spec: StreamSpec, seeds: list[int] | tuple[int, ...], cache_dir: str | None = "runs/detector_bench"
) -> Stream:
    """The streams of `spec` for `seeds`, from the cache where present (one .npz per seed, written atomically)."""
    seeds = [int(s) for s in seeds]
    path = lambda s: os.path.join(cache_dir, f"{spec.key()}_{s}.npz") if cache_dir else None
    have = {s: dict(np.load(path(s))) for s in seeds if cache_dir and os.path.exists(path(s))}
    missing = [s for s in seeds if s not in have]
    # a trained policy's seeds run as one batch; the others seed by seed, each cached once done (resumable)
    batches = [missing] if spec.policy == "trained" else [[s] for s in missing]
    for batch in batches if missing else []:
        for s, d in zip(batch, _generate(spec, batch), strict=True):
            have[s] = d
            if cache_dir:
                os.makedirs(cache_dir, exist_ok=True)
                tmp = path(s) + ".tmp.npz"
                np.savez(tmp, **d)
                os.replace(tmp, path(s))
    L = max(len(have[s]["mode"]) for s in seeds)
    L = L if L <= PAD else -(-L // PAD) * PAD  # a bucket: streams of similar length share a compiled program
    pad = lambda x, fill: np.concatenate([x, np.full((L - len(x), *x.shape[1:]), fill, x.dtype)])
    get = lambda k, fill: np.stack([pad(have[s][k], fill) for s in seeds])
    valid = np.stack([np.arange(L) < len(have[s]["mode"]) for s in seeds])
    position = get("position", np.nan) if spec.drift is not None else None
    return Stream(
        get("obs", 0),
        get("action", 0),
        get("next_obs", 0),
        valid,
        get("end", False),
        get("mode", -1),
        tuple(seeds),
        position,
    )
