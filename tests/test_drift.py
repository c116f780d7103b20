"""Physics that drift inside episodes (`EnvConfig.drift`): validated before compile, the drift process moves as it
promises (a triangle wave, a reflected walk), the parameters are interpolated exactly between the table's modes,
and in training the position carries over from one episode to the next, step by step, into the tables."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cohac_jax.config import ConfigError, EnvConfig, HacConfig
from cohac_jax.detector.config import DetectorConfig
from cohac_jax.envs import make_env
from cohac_jax.envs.base import drift_params
from cohac_jax.envs.modes import drift_step
from cohac_jax.experiment import loop
from cohac_jax.experiment.brax_agents import BraxExperimentConfig
from cohac_jax.experiment.config import ExperimentConfig, ProtocolConfig

TINY_HAC = HacConfig(levels=2, horizon=6, hidden=(16,), batch_size=32, updates_per_episode=2, buffer_episodes=3)
MASSES = {"mass": (1.0, 2.0, 3.0)}


def tiny(agent: str, drift: str = "linear", drift_steps: int = 50, episodes: int = 6) -> ExperimentConfig:
    return ExperimentConfig(
        agent=agent,
        env=EnvConfig(mode_table=MASSES, max_actions=36, drift=drift, drift_steps=drift_steps),
        hac=TINY_HAC,
        detector=DetectorConfig(max_modules=3, window=12, batch_size=8, warmup_windows=1),
        protocol=ProtocolConfig(episodes=episodes, test_every=episodes, test_episodes_per_mode=1, chunk_episodes=3),
        seeds=(0, 1),
    )


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        (
            {"drift": "sine", "drift_steps": 10},
            r"EnvConfig.drift = 'sine' is invalid: allowed one of \['off', 'linear'",
        ),
        ({"drift": "linear", "drift_steps": 0}, r"EnvConfig.drift_steps = 0 is invalid: allowed an int in \[2, "),
        ({"drift": "linear", "drift_steps": 1}, r"EnvConfig.drift_steps = 1 is invalid"),
        ({"drift": "random_walk", "drift_steps": 2.5}, r"EnvConfig.drift_steps = 2.5 is invalid"),
        ({"drift_steps": 100}, r"EnvConfig.drift_steps = 100 is invalid: allowed 0 without a drift"),
        ({"drift": "linear", "drift_steps": 100, "modes": "stationary"}, r"drift = 'linear' is invalid: .* one mode"),
        ({"drift": "linear", "drift_steps": 100, "modes": "torque_sign"}, r"'torque_sign' varying across modes"),
        ({"drift": "linear", "drift_steps": 100, "modes": "mass", "switch_steps": 50}, r"switch_steps = 50 .* drift"),
        ({"drift": "linear", "drift_steps": 100, "name": "ant_reacher", "modes": "torque_sign"}, r"for env 'ant_r"),
        # the ends of a drift are a mode table's entries, checked against the parameter's physical range
        ({"drift": "linear", "drift_steps": 100, "mode_table": {"mass": (1.0, 2000.0)}}, r"mass"),
    ],
)
def test_bad_drift_fields_name_the_field(fields, match):
    with pytest.raises(ConfigError, match=match):
        EnvConfig(**fields)


def test_a_drift_needs_one_episode_per_run_and_no_brax_agent():
    cfg = tiny("hac")
    with pytest.raises(ConfigError, match=r"envs_per_run = 2 is invalid: allowed 1 with env.drift"):
        cfg.replace(protocol=cfg.protocol.replace(envs_per_run=2))
    with pytest.raises(ConfigError, match=r"EnvConfig.drift = 'linear' is invalid: allowed 'off' for the Brax agent"):
        BraxExperimentConfig(agent="brax_ppo", env=cfg.env.replace(switch_every=64))


def _walk(drift: str, steps: int, n: int, top_modes: int = 3) -> np.ndarray:
    def body(c, k):
        p, t = c
        p = drift_step(k, p, t, top_modes, drift, steps)
        return (p, t + 1), p

    _, ps = jax.lax.scan(body, (jnp.zeros(()), jnp.zeros((), jnp.int32)), jax.random.split(jax.random.PRNGKey(5), n))
    return np.concatenate([[0.0], np.asarray(ps)])


def test_linear_drift_is_a_triangle_wave_between_the_first_and_the_last_mode():
    p = _walk("linear", 40, 200)
    t = np.arange(201)
    expected = 2.0 * np.where(t % 80 <= 40, t % 80, 80 - t % 80) / 40
    np.testing.assert_allclose(p, expected, atol=1e-6)
    assert p.max() == pytest.approx(2.0) and p[40] == pytest.approx(2.0) and p[80] == pytest.approx(0.0)


def test_random_walk_stays_in_range_and_spreads_over_it_in_drift_steps():
    p = _walk("random_walk", 400, 40_000)
    assert p.min() >= 0.0 and p.max() <= 2.0
    # per-step std 2 / sqrt(400) = 0.1 (reflection only folds a step back)
    d = np.abs(np.diff(p))
    assert 0.07 < np.sqrt(np.mean(d**2)) < 0.13
    assert (p < 0.5).mean() > 0.1 and (p > 1.5).mean() > 0.1  # it visits both ends


def test_drift_parameters_are_the_modes_at_integers_and_interpolate_between():
    env = make_env("pendulum", 100)
    table = env.mode_table(EnvConfig(mode_table={"mass": (1.0, 2.0, 4.0), "length": (0.5, 0.5, 1.0)}).table)
    for m in range(3):
        at = drift_params(table, jnp.float32(m))
        assert float(at.mass) == float(table.mass[m]) and float(at.length) == float(table.length[m])
    mid = drift_params(table, jnp.float32(1.5))
    assert float(mid.mass) == pytest.approx(3.0) and float(mid.length) == pytest.approx(0.75)
    assert float(drift_params(table, jnp.float32(0.25)).mass) == pytest.approx(1.25)


def test_the_drift_goes_on_across_episodes_step_by_step():
    out = loop.run(tiny("cohac"), progress=False, checkpoint=False)
    train = out["train"].sort_values(["run", "episode"])
    for _, g in train.groupby("run"):
        # each episode starts where the run's steps so far put the triangle wave (50 steps a leg, 3 modes)
        t = np.concatenate([[0], np.cumsum(g["length"].to_numpy())[:-1]])
        expected = 2.0 * np.where(t % 100 <= 50, t % 100, 100 - t % 100) / 50
        np.testing.assert_allclose(g["drift_position"].to_numpy(), expected, atol=1e-4)
        np.testing.assert_array_equal(g["true_mode"].to_numpy(), np.round(expected).astype(int))
        per_mode = g[[c for c in g if "_mode_" in c]].to_numpy().sum(axis=1)  # every step counted in one mode
        np.testing.assert_array_equal(per_mode, g["length"].to_numpy())
    assert train["switches"].sum() > 0
    assert sorted(out["tests"]["mode"].unique()) == [0, 1, 2]  # the table's masses are the test points
    w = out["windows"]  # each window records where the drift stood at its close
    assert w["true_position"].between(0.0, 2.0).all() and w["true_position"].nunique() > 3
    np.testing.assert_array_equal(w["true_mode"], np.round(w["true_position"]).astype(int))


def test_the_oracle_under_a_drift_is_one_module_fed_the_true_position():
    from cohac_jax.experiment.programs import build_agent
    from cohac_jax.hac.episode import _inputs

    agent = build_agent(tiny("oracle"))
    assert agent.wiring.value_input and not agent.wiring.oracle
    assert [lv.n_modules for lv in agent.hac.levels] == [1, 1]
    plain = build_agent(tiny("oracle").replace(env=EnvConfig(mode_table=MASSES, max_actions=36)))
    assert not plain.wiring.value_input and plain.hac.levels[0].n_modules == 3
    # its input: the position scaled to [0, 1] in training, a test episode's mode in tests
    modules, ctx = _inputs(agent.hac, agent.wiring, jnp.array([0, 1, 2]), jnp.array([0.0, 0.8, 2.0]))
    np.testing.assert_array_equal(modules, 0)
    np.testing.assert_allclose(ctx, [[0.0], [0.4], [1.0]])
    np.testing.assert_allclose(_inputs(agent.hac, agent.wiring, jnp.array([0, 1, 2]))[1], [[0.0], [0.5], [1.0]])
