"""The default detector: the action-response test on the env's action-response rows, its fallback to the thesis's
test where the action test has no variant, the presets' pinned thesis detector beside their `cohac_action` runs,
and `cohac detector-bench` on a user's mode table."""

import json

import pytest
from typer.testing import CliRunner

from cohac_jax.bench import detector as B
from cohac_jax.bench import streams
from cohac_jax.cli.main import app
from cohac_jax.config import ConfigError, EnvConfig, HacConfig
from cohac_jax.detector.config import DEFAULT_TEST_FIELDS, THESIS, DetectorConfig
from cohac_jax.envs import make_env
from cohac_jax.envs.ant_reacher import N_QPOS, N_QVEL
from cohac_jax.experiment import presets
from cohac_jax.experiment.agents import make_agent

QVEL = tuple(range(N_QPOS, N_QPOS + N_QVEL))


def _detector(env_name: str, cfg: DetectorConfig, agent: str = "cohac", mode_set=None):
    env = make_env(env_name)
    n = 2 if mode_set is None else env.n_modes(mode_set)
    return make_agent(agent, env, HacConfig(levels=2), cfg.replace(max_modules=max(2, n)), n).detector


def test_the_default_is_the_action_test_on_the_envs_rows():
    d = DetectorConfig()
    assert (d.spawn_test, d.test, d.close_at_episode_end, d.action_rho, d.action_rows) == (
        "auto",
        "action",
        True,
        0.5,
        "env",
    )
    assert _detector("pendulum", d).action_rows == (2,)  # thdot
    assert _detector("ant_reacher", d).action_rows == QVEL == tuple(range(15, 29))
    assert make_env("ant_reacher").obs_dim == 29
    # a user's mode table changes the physics, not the obs layout: it reads the env's rows
    table = EnvConfig(name="pendulum", mode_table={"length": (0.5, 1.0)}).table
    assert _detector("pendulum", d, mode_set=table).action_rows == (2,)
    # action_rows overrides the env's; () reads every row
    assert _detector("pendulum", d.replace(action_rows=(0, 2))).action_rows == (0, 2)
    assert _detector("ant_reacher", d.replace(action_rows=())).action_rows == ()


def test_fallback_to_the_thesis_test_where_the_action_test_does_not_combine():
    assert DetectorConfig(persistent_buffer=True).test == "thesis"
    assert DetectorConfig(kind="cusum").test == "thesis"
    assert _detector("pendulum", DetectorConfig(), agent="cohac_buffer").cfg.test == "thesis"
    for bad in (dict(persistent_buffer=True), dict(kind="cusum")):
        with pytest.raises(ConfigError, match="spawn_test"):
            DetectorConfig(spawn_test="action", **bad)
    with pytest.raises(ConfigError, match="spawn_test"):
        DetectorConfig(spawn_test="actions")
    for rows in ("all", (1, 1), (-1,), (True,)):
        with pytest.raises(ConfigError, match="action_rows"):
            DetectorConfig(action_rows=rows)
    with pytest.raises(ConfigError, match="action_rows"):
        _detector("pendulum", DetectorConfig(action_rows=(3,)))  # the pendulum has 3 obs rows
    thesis = (THESIS.test, THESIS.close_at_episode_end, THESIS.action_rho, THESIS.action_rows)
    assert thesis == ("thesis", False, 0.5, ())


@pytest.mark.parametrize("stem", ["fig5_3", "fig5_6", "fig5_9", "fig5_11", "fig5_13"])
@pytest.mark.parametrize("form", ["", "-smoke", "-cpu"])
def test_presets_run_the_default_beside_the_pinned_thesis_detector(stem, form):
    runs = dict(presets.get(stem + form).runs)
    new = runs["cohac_action"]
    assert new.agent == "cohac" and new.detector.test == "action"
    d0 = DetectorConfig()
    fields = DEFAULT_TEST_FIELDS
    for f in fields:
        assert getattr(new.detector, f) == getattr(d0, f), f
    thesis_run = runs["cohac_5modules" if stem == "fig5_11" else "cohac"]
    for f in fields:
        assert getattr(thesis_run.detector, f) == getattr(THESIS, f), f
    # the variant differs from the figure's CoHAC run in the detector's test alone
    assert new.detector.replace(**{f: getattr(THESIS, f) for f in fields}) == thesis_run.detector


def test_stream_of_a_user_mode_table():
    spec = streams.StreamSpec.parse("pendulum/length=0.5,1.0:scripted")
    assert (spec.name, spec.n_modes, spec.modes) == ("pendulum/length=0.5,1.0:scripted", 2, "custom")
    assert streams.StreamSpec.parse("pendulum/length=[0.5,1.0]:scripted") == spec
    two = streams.StreamSpec.parse("pendulum/length=0.5,1.0,2.0;mass=1,2,1:random")
    assert two.n_modes == 3 and two.mode_set.column("mass") == (1.0, 2.0, 1.0)
    assert spec.key() != streams.StreamSpec.parse("pendulum/length=0.5,2.0:scripted").key()
    for bad, field in (
        ("pendulum/length=0.5,x:scripted", "length=0.5,x"),
        ("pendulum/lenght=0.5,1:scripted", "lenght"),
        ("pendulum/length=-1,1:scripted", r"mode_table.length\[0\]"),
        ("pendulum/length=0.5,1;mass=1:scripted", "different lengths"),
    ):
        with pytest.raises(ConfigError, match=field):
            streams.StreamSpec.parse(bad)


def test_detector_bench_on_a_user_mode_table(tmp_path):
    out = tmp_path / "r.json"
    args = ["detector-bench", "--streams", "pendulum/length=0.5,1.0:scripted", "--seeds", "0", "--switch-every", "2"]
    args += ["--blocks", "2", "--arms", "known", "--cache", str(tmp_path), "--json", str(out)]
    args += ["--setting", "tiny:window=50,batch_size=10,warmup_windows=1"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    (r,) = json.loads(out.read_text())
    assert (r["mode_set"], r["mode_table"], r["label"]) == ("pendulum/length=0.5,1.0", {"length": [0.5, 1.0]}, "tiny")
    assert r["setting"]["spawn_test"] == "auto" and 0.5 <= r["matched_accuracy"] <= 1.0
    bad = ["detector-bench", "--streams", "pendulum/length=0:scripted", "--cache", str(tmp_path)]
    bad = CliRunner().invoke(app, bad)
    assert bad.exit_code != 0 and "length" in bad.output


def test_bench_settings_are_relative_to_the_thesis_detector():
    assert B.parse_setting("thesis") == ("thesis", THESIS)
    assert B.parse_setting("defaults") == ("defaults", DetectorConfig())
