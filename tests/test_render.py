"""`cohac render`: a trained smoke run's checkpoint -> one greedy episode, drawn as a GIF."""

import re
import subprocess

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from cohac_jax import render
from cohac_jax.cli.main import app
from cohac_jax.envs.base import mode_params
from cohac_jax.experiment import programs as protocol
from cohac_jax.hac import episode as H

runner = CliRunner()


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("render") / "smoke")
    res = runner.invoke(app, ["train", "--preset", "quick-smoke", "--agent", "cohac", "--out", out, "--no-progress"])
    assert res.exit_code == 0, res.output
    return out


def test_rollout_is_the_test_episode(trained):
    """The host-side, step-by-step episode is the compiled test episode: same length, same success."""
    run = render.load_run(trained)
    assert run.config.agent == "cohac" and run.agent.wiring.tracker is not None
    hac, wiring = run.agent.hac, run.agent.wiring
    table = hac.env.mode_table(run.config.env.modes)
    first = jax.tree_util.tree_map(lambda x: x[:1], run.state)  # run 0 (seed 0), the one rendered by default
    for mode in (0, 1):
        trace = render.rollout(run, mode=mode)
        key = protocol.test_keys(run.config, render.RENDER_PHASE)[0]
        key = jax.random.fold_in(jax.random.fold_in(key, mode), 0)
        modes = jnp.asarray([mode], jnp.int32)
        params = jax.vmap(lambda m: mode_params(table, m))(modes)
        _, m = H.test_episode(hac, wiring, first.agent, first.tracker, params, key[None], modes)
        assert trace.steps == int(m["length"][0])
        assert trace.success == bool(m["success"][0])
        # the module the moduled level acted with, step by step, adds up to the episode's usage
        usage = np.bincount(trace.module, minlength=m["usage"].shape[1])
        np.testing.assert_array_equal(usage, np.asarray(m["usage"][0]))
        assert trace.obs.shape == (trace.steps + 1, 3) and len(trace.goals) == hac.L
        # the top level's goal is the test end goal throughout
        np.testing.assert_allclose(trace.goals[-1], 0.0)


def test_render_writes_a_gif_with_the_frames(trained, tmp_path):
    gif = str(tmp_path / "ep.gif")
    res = runner.invoke(app, ["render", trained, "--mode", "1", "--every", "15", "--out", gif])
    assert res.exit_code == 0, res.output
    assert f"wrote {gif}" in res.output
    steps = int(res.stdout.split(": ")[1].split(" steps")[0])  # stdout: the progress goes to stderr
    with Image.open(gif) as im:
        assert im.n_frames == len(render._frames(steps, 15, None))
        assert im.size[0] > 100 and im.size[1] > 100
    ffmpeg = render.ffmpeg_exe()  # on PATH, or the binary of imageio-ffmpeg (the dev extra)
    if ffmpeg:  # the MP4 beside the GIF: every frame, decoded back by ffmpeg
        mp4 = str(tmp_path / "ep.mp4")
        assert f"wrote {mp4}" in res.output
        probe = subprocess.run([ffmpeg, "-i", mp4, "-map", "0:v:0", "-f", "null", "-"], capture_output=True, text=True)
        assert probe.returncode == 0, probe.stderr[-500:]
        decoded = int(re.findall(r"frame=\s*(\d+)", probe.stderr)[-1])
        assert decoded == len(render._frames(steps, 15, None))
    png = render.save_frame(render.rollout(render.load_run(trained), mode=1), str(tmp_path / "f.png"), step=10)
    with Image.open(png) as im:
        assert len(set(np.asarray(im.convert("L")).ravel().tolist())) > 10  # something is drawn


@pytest.mark.parametrize(
    "args, message",
    [
        (["--mode", "2"], "--mode 2"),
        (["--seed", "7"], "--seed 7"),
        (["--agent", "ddpg"], "--agent 'ddpg'"),
    ],
)
def test_render_bad_input_is_a_clear_error(trained, args, message):
    res = runner.invoke(app, ["render", trained, *args])
    assert res.exit_code == 2
    assert message in res.output


def test_render_needs_a_results_directory(tmp_path):
    res = runner.invoke(app, ["render", str(tmp_path)])
    assert res.exit_code == 2 and "not a cohac-jax results directory" in res.output


def test_ant_frames_show_the_goal_markers():
    """MuJoCo's offscreen renderer (EGL or OSMesa, in a child process) draws the ant with a red end-goal sphere."""
    from cohac_jax.envs.ant_reacher import INIT_JOINTS, INIT_QUAT, INIT_Z

    qpos = np.array([[0.0, 0.0, INIT_Z, *INIT_QUAT, *INIT_JOINTS]] * 2, np.float32)
    markers = np.array([[[5.0, 5.0, 0.5]], [[50.0, 50.0, 0.5]]], np.float32)  # in view, then far out of it
    try:
        images, backend = render.ant_images(qpos, markers, 160, 120)
    except render.RenderError as e:
        pytest.skip(str(e))  # no OpenGL here: the error names what to install
    assert images.shape == (2, 120, 160, 3) and backend in render.GL_BACKENDS
    red = lambda im: int(np.sum((im[..., 0] > 150) & (im[..., 1] < 80) & (im[..., 2] < 80)))
    assert red(images[0]) > 5 and red(images[1]) == 0


def test_trained_policy_stream_is_the_policys_episodes(trained, tmp_path):
    """`cohac detector-bench --policy DIR`'s `trained` stream: rollouts of the checkpoint's agent, each
    transition the pendulum's physics under the mode it is labelled with, episodes back to back."""
    from cohac_jax.bench import streams
    from cohac_jax.envs import make_env

    spec = streams.StreamSpec(policy="trained", policy_dir=f"{trained}/cohac", switch_every=1, blocks=2)
    s = streams.make_stream(spec, [0, 1], str(tmp_path))
    env = make_env("pendulum", 1000)
    table = env.mode_table("torque_sign")
    for j in range(2):
        v = s.valid[j]
        obs, act, nxt, end, mode = s.obs[j][v], s.action[j][v], s.next_obs[j][v], s.end[j][v], s.mode[j][v]
        assert end.sum() == 2 and end[-1] and set(mode[: np.flatnonzero(end)[0] + 1]) == {0} and mode[-1] == 1
        inside = ~end[:-1]  # consecutive steps of one episode chain
        np.testing.assert_allclose(nxt[:-1][inside], obs[1:][inside], atol=1e-6)
        state = jax.vmap(
            lambda o: type(env.reset(mode_params(table, 0), jax.random.PRNGKey(0)))(jnp.arctan2(o[1], o[0]), o[2])
        )(jnp.asarray(obs))
        for m in (0, 1):  # the labelled mode's physics reproduces next_obs; the other mode's does not
            p = mode_params(table, m)
            pred = np.asarray(jax.vmap(lambda st, a, p=p: env.observe(env.step(p, st, a)))(state, jnp.asarray(act)))
            err = np.abs(pred - nxt).max(1)
            moved = np.abs(act[:, 0]) > 0.2
            assert np.all(err[mode == m] < 1e-4), (j, m, err[mode == m].max())
            assert np.median(err[(mode != m) & moved]) > 1e-4, (j, m)
    assert not np.array_equal(s.action[0][:50], s.action[1][:50])  # seeds 0 and 1: different rollouts
