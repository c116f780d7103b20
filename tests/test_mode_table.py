"""Modes of one's own: user mode tables are validated before compile, the named sets are tables with the same
arrays and results as before, and a 4-mode table runs end to end (train, per-mode tests, figures)."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from cohac_jax.checkpoint import fingerprint
from cohac_jax.config import ConfigError, EnvConfig, HacConfig
from cohac_jax.detector.config import DetectorConfig
from cohac_jax.envs import make_env
from cohac_jax.envs.base import mode_params
from cohac_jax.envs.mode_table import n_modes_of, resolve
from cohac_jax.experiment import loop, presets
from cohac_jax.experiment import programs as protocol
from cohac_jax.experiment.agents import AGENTS
from cohac_jax.experiment.config import ExperimentConfig, ProtocolConfig
from cohac_jax.plots import data, success
from cohac_jax.plots import modes as plots_modes

TINY_HAC = HacConfig(levels=2, horizon=6, hidden=(16,), batch_size=32, updates_per_episode=2, buffer_episodes=3)
FOUR = {"length": [0.5, 0.5, 1.0, 1.0], "torque_sign": [1, -1, 1, -1]}


def tiny(agent: str, env: EnvConfig, modules: int = 2, episodes: int = 4) -> ExperimentConfig:
    return ExperimentConfig(
        agent=agent,
        env=env,
        hac=TINY_HAC,
        detector=DetectorConfig(max_modules=modules, known_modes=modules, window=12, batch_size=8, warmup_windows=1),
        protocol=ProtocolConfig(episodes=episodes, test_every=episodes, test_episodes_per_mode=1, chunk_episodes=4),
        seeds=(0, 1),
    )


# --- validation, before anything compiles --------------------------------------------------------
@pytest.mark.parametrize(
    "env, table, match",
    [
        ("pendulum", {"lenght": [0.5]}, r"unknown parameter\(s\) \['lenght'\].*allowed: \['mass', 'length'"),
        ("pendulum", {"length": [0.5, 1.0], "mass": [1.0]}, r"different lengths \{'length': 2, 'mass': 1\}"),
        ("pendulum", {"length": [0.5, -1.0]}, r"EnvConfig.mode_table.length\[1\] = -1.0 is invalid.*\[0.01, 10\] m"),
        ("pendulum", {"damping": [0.1, -0.1]}, r"mode_table.damping\[1\]"),
        ("pendulum", {"gravity": [9.81, 200]}, r"mode_table.gravity\[1\] = 200"),
        ("pendulum", {"mass": [0.0]}, r"mode_table.mass\[0\] = 0.0"),
        ("pendulum", {"torque_sign": [1, 0.5]}, r"mode_table.torque_sign\[1\] = 0.5 is invalid: allowed -1 or 1"),
        ("pendulum", {"mass": ["heavy"]}, r"mode_table.mass\[0\] = 'heavy'"),
        ("pendulum", {"length": 0.5}, r"mode_table.length = 0.5 is invalid: allowed a non-empty list"),
        ("pendulum", {}, r"mode_table = \{\} is invalid"),
        ("ant_reacher", {"leg_sign": [[1, 1, 1]]}, r"mode_table.leg_sign\[0\] = \[1, 1, 1\].*list of 4 values"),
        ("ant_reacher", {"mass_scale": [1.0, 100.0]}, r"mode_table.mass_scale\[1\] = 100.0"),
        ("ant_reacher", {"friction": [0.0]}, r"mode_table.friction\[0\]"),
        ("ant_reacher", {"length": [1.0]}, r"unknown parameter\(s\) \['length'\] for env 'ant_reacher'"),
    ],
)
def test_bad_tables_name_the_field(env, table, match):
    with pytest.raises(ConfigError, match=match):
        EnvConfig(name=env, mode_table=table)


def test_a_named_set_and_a_table_do_not_mix_but_replace_each_other():
    with pytest.raises(ConfigError, match=r"EnvConfig.modes = 'mass' is invalid: allowed 'custom'"):
        EnvConfig(modes="mass", mode_table={"length": [0.5]})
    e = EnvConfig(mode_table={"length": [0.5, 1.0]})
    assert e.modes == "custom" and e.n_modes == 2 and e.table.column("mass") == (1.0, 1.0)
    assert e.replace(modes="mass").mode_table is None and e.replace(modes="mass").n_modes == 3
    assert EnvConfig(modes="mass").replace(mode_table={"gravity": [1.0]}).modes == "custom"
    assert EnvConfig(**e.to_dict()) == e  # config.json round-trips
    with pytest.raises(ConfigError, match="max_modules"):  # the agents' checks see the table's mode count
        tiny("cohac", EnvConfig(mode_table=FOUR))


def test_set_overrides_build_a_table(tmp_path):
    cfg = tiny("cohac", EnvConfig(modes="torque_sign"))
    c = presets.apply_overrides(
        cfg, ["env.mode_table.length=[0.5,1.0,2.0,3.0]", "env.mode_table.mass=[1,2,3,4]", "detector.max_modules=4"]
    )
    assert c.env.modes == "custom" and c.env.n_modes == 4 and c.env.table.column("torque_sign") == (1.0,) * 4
    assert c.env.table.column("mass") == (1.0, 2.0, 3.0, 4.0)
    whole = presets.apply_overrides(cfg, ['env.mode_table={"gravity": [9.81, 1.62]}'])
    assert whole.env.table.column("gravity") == (9.81, 1.62)
    with pytest.raises(ConfigError, match="only env.mode_table takes a sub-field"):
        presets.parse_override("env.switch_every.x=3")
    with pytest.raises(ConfigError, match=r"unknown parameter\(s\) \['colour'\]"):
        presets.apply_overrides(cfg, ["env.mode_table.colour=[1,2]"])
    # a preset file: a variant's mode_table replaces the base's named set, a variant's `modes` a base table
    (tmp_path / "mine.toml").write_text(
        'agents = ["hac"]\nseeds = [0]\n[env]\nmodes = "torque_sign"\n[detector]\nmax_modules = 3\n'
        '[variants.mine]\nagent = "cohac"\n[variants.mine.env.mode_table]\nlength = [0.5, 1.0, 0.5]\n'
        "gravity = [9.81, 9.81, 3.7]\n"
    )
    runs = dict(presets.get(str(tmp_path / "mine.toml")).runs)
    assert runs["hac"].env.modes == "torque_sign" and runs["hac"].env.mode_table is None
    assert runs["mine"].env.modes == "custom" and runs["mine"].env.table.column("gravity") == (9.81, 9.81, 3.7)
    (tmp_path / "table.toml").write_text(
        'agents = ["hac"]\nseeds = [0]\n[env.mode_table]\nmass = [1.0, 2.0]\n'
        '[variants.named]\nagent = "hac"\nenv = { modes = "mass" }\n'
    )
    runs = dict(presets.get(str(tmp_path / "table.toml")).runs)
    assert runs["hac"].env.n_modes == 2 and runs["named"].env.modes == "mass" and runs["named"].env.mode_table is None
    (tmp_path / "both.toml").write_text('agents = ["hac"]\n[env]\nmodes = "mass"\n[env.mode_table]\nmass = [1.0]\n')
    with pytest.raises(ConfigError, match="EnvConfig.modes = 'mass' is invalid"):  # one layer, both: ambiguous
        presets.get(str(tmp_path / "both.toml"))


# --- the named sets are tables: same arrays, same programs, same results -----------------------------
def test_named_sets_keep_their_arrays():
    pend = make_env("pendulum")
    legacy = {  # the arrays the named sets had before mode tables (float32)
        "stationary": dict(mass=[1.0], torque_sign=[1.0]),
        "torque_sign": dict(mass=[1.0, 1.0], torque_sign=[1.0, -1.0]),
        "mass": dict(mass=[1.0, 0.1, 50.0], torque_sign=[1.0, 1.0, 1.0]),
    }
    for name, cols in legacy.items():
        t = pend.mode_table(name)
        n = len(cols["mass"])
        want = dict(cols, length=[0.5] * n, damping=[0.1] * n, gravity=[9.81] * n)
        for k, v in want.items():
            got = getattr(t, k)
            assert got.dtype == jnp.float32 and np.array_equal(got, np.asarray(v, np.float32)), (name, k)
        assert pend.mode_table(name) is not None and EnvConfig(modes=name).n_modes == n == n_modes_of({"modes": name})
    ant = make_env("ant_reacher")
    for name, signs in {"stationary": [1.0], "torque_sign": [1.0, -1.0]}.items():
        t = ant.mode_table(name)
        assert np.array_equal(t.action_sign, np.repeat(np.asarray(signs, np.float32)[:, None], 8, axis=1))
        assert t.model_fields == () and ant.model_of(mode_params(t, 0)) is ant.mjx_model  # the model untouched


def test_named_set_fingerprints_are_unchanged():
    # what a results directory written before mode tables holds: its config must still match (resume works)
    env = EnvConfig(modes="mass").to_dict()
    assert env["mode_table"] is None
    old = {**tiny("hac", EnvConfig(modes="mass")).to_dict()}
    old["env"] = {k: v for k, v in old["env"].items() if k != "mode_table"}
    assert fingerprint(old) == fingerprint(tiny("hac", EnvConfig(modes="mass")).to_dict())
    custom = tiny("hac", EnvConfig(mode_table={"mass": [1.0, 0.1, 50.0]})).to_dict()
    other = tiny("hac", EnvConfig(mode_table={"mass": [1.0, 0.1, 40.0]})).to_dict()
    assert len({fingerprint(old), fingerprint(custom), fingerprint(other)}) == 3  # the table is in the fingerprint


def test_a_named_set_runs_exactly_as_its_table():
    # the main job's smoke hac: test_agents' program (the same worker: conftest.SHARED_WORKER)
    cfg = dict(presets.get("main-smoke").runs)["hac"]
    assert cfg.env.modes == "torque_sign" and cfg.env.mode_table is None
    named = loop.run(cfg, progress=False)
    table = cfg.replace(env=cfg.env.replace(mode_table={"torque_sign": [1, -1]}))
    assert table.env.modes == "custom"
    as_table = loop.run(table, progress=False)
    for t in ("train", "tests"):
        pd.testing.assert_frame_equal(named[t], as_table[t])
    assert as_table["summary"]["mode_table"]["torque_sign"] == [1.0, -1.0]


# --- the ant: MJX model fields swapped per run --------------------------------------------------------
def test_ant_mode_swaps_match_a_model_built_with_that_physics():
    """A mode's mjx.Model (base model, swapped leaves) is leaf for leaf and in its static fields the model
    compiled from MuJoCo with that physics, so MJX steps it as that model; runs in different modes step in one
    batched program (traced here, not compiled: MJX compiles slowly on a CPU)."""
    from mujoco import mjx

    from cohac_jax.envs.ant_reacher import AntReacher, build_mj_model, edit_model

    env = AntReacher(frame_skip=1)
    e = EnvConfig(
        name="ant_reacher", mode_table={"mass_scale": [1.0, 2.0], "friction": [1.0, 0.3], "gravity": [9.81, 4.0]}
    )
    table = env.mode_table(e.table)
    direct = mjx.put_model(edit_model(build_mj_model(), 2.0, 0.3, 4.0), impl="jax")
    for mode, want in ((0, env.mjx_model), (1, direct)):
        got = env.model_of(mode_params(table, mode))
        assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(want)  # static fields too
        for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want), strict=True):
            assert np.array_equal(np.asarray(a), np.asarray(b))
    assert float(direct.opt.gravity[2]) == -4.0 and float(direct.geom_friction[0, 0]) == np.float32(0.3)
    params = jax.vmap(lambda m: mode_params(table, m))(jnp.array([0, 1]))
    states = jax.eval_shape(jax.vmap(env.reset), params, jax.random.split(jax.random.key(0), 2))
    stepped = jax.eval_shape(jax.vmap(env.step), params, states, jnp.zeros((2, 8)))
    assert stepped.qpos.shape == (2, 15)
    # leg signs: the front-right leg's two actuators (hip_2, ankle_2) flip; the model stays untouched
    legs = env.mode_table(EnvConfig(name="ant_reacher", mode_table={"leg_sign": [[1, -1, 1, 1]]}).table)
    assert legs.action_sign[0].tolist() == [1, 1, 1, 1, -1, -1, 1, 1] and legs.model_fields == ()


# --- any number of modes: every agent, the detector, the protocol and the figures -------------------------
@pytest.mark.parametrize("agent", AGENTS)
def test_every_agent_compiles_for_a_four_mode_table(agent):
    """Each agent's training chunk and test phase trace with a 4-mode table (abstract evaluation: shapes
    only, no XLA compile); the test phase returns one block of episodes per mode."""
    cfg = tiny(agent, EnvConfig(mode_table=FOUR, max_actions=36, switch_every=2), modules=4, episodes=8)
    a = protocol.build_agent(cfg)
    state = jax.eval_shape(lambda: protocol.init_state(a, cfg))
    modes = jnp.asarray(protocol.training_modes(cfg))
    assert sorted(set(np.asarray(modes).ravel().tolist())) == [0, 1, 2, 3]
    # the chunk and phase shapes of `test_four_mode_table_end_to_end`'s run, so its cohac programs reuse these traces
    out_state, m = jax.eval_shape(lambda s, md: protocol.train_chunk(a, cfg.env.table, 1, s, md), state, modes[:, :4])
    assert m["success"].shape == (4, 2)
    t = jax.eval_shape(
        lambda s, k: protocol.test_phase(a, cfg.env.table, 4, 1, False, s, k), state, protocol.test_keys(cfg, 0)
    )
    assert t["success"].shape == (4, 1, 2)
    if agent in ("oracle", "onehot"):  # these see the true mode: their shapes follow the table
        assert a.wiring.n_modes == 4


def test_four_mode_table_end_to_end(tmp_path):
    """CoHAC with a 4-mode detector on a user's 4-mode pendulum: trains, writes tests.csv per mode, draws the
    per-mode and mode-trace figures."""
    out = tmp_path / "cohac"
    cfg = tiny("cohac", EnvConfig(mode_table=FOUR, max_actions=36, switch_every=2), modules=4, episodes=8)
    res = loop.run(cfg, out=str(out), progress=False)
    tests = pd.read_csv(out / "tests.csv")
    assert sorted(tests["mode"].unique()) == [0, 1, 2, 3] and len(tests) == 4 * 2
    assert sorted(res["train"]["true_mode"].unique()) == [0, 1, 2, 3]
    stored = json.loads((out / "config.json").read_text())
    assert stored["env"]["modes"] == "custom" and stored["env"]["mode_table"]["length"] == [0.5, 0.5, 1.0, 1.0]
    assert n_modes_of(stored["env"]) == 4 and res["summary"]["mode_table"]["length"] == [0.5, 0.5, 1.0, 1.0]
    assert resolve("pendulum", stored["env"]["mode_table"]) == cfg.env.table
    from cohac_jax.checkpoint import Checkpointer

    ckpt = Checkpointer(str(out / "checkpoints"))
    _, meta = ckpt.restore(ckpt.latest(), res["state"], fingerprint(cfg.to_dict()))
    ckpt.close()
    assert meta["mode_table"] == cfg.env.table.to_dict()  # the checkpoint carries the resolved table
    with pytest.raises(loop.RunDirError, match="different config"):  # the table is part of the fingerprint
        other = cfg.replace(env=cfg.env.replace(mode_table={**FOUR, "length": [0.5, 0.5, 1.0, 2.0]}))
        loop.run(other, out=str(out), resume=True, progress=False)
    per_mode = success.fig_5_9(str(tmp_path), tmp_path / "per_mode.png")
    trace = plots_modes.fig_5_7(str(tmp_path), tmp_path / "trace.png")
    assert os.path.getsize(per_mode) > 10_000 and os.path.getsize(trace) > 10_000
    assert data.mode_label(stored, 2) == "mode 2 (length 1, torque_sign 1)"
