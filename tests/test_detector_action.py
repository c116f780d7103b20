"""The action-response window test (`spawn_test = "action"`, detector_action.py) on synthetic linear systems."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_detector import A0, B0, UNKNOWN, matched, simulate, stream

from cohac_jax.checkpoint import fingerprint
from cohac_jax.config import ConfigError
from cohac_jax.detector.action import control_mismatch
from cohac_jax.detector.config import THESIS, DetectorConfig
from cohac_jax.detector.tracker import Detector


def test_mismatch_is_zero_for_the_right_action_response_and_one_for_the_flipped_sign():
    det = Detector(3, 1, DetectorConfig())
    p = det.init(jax.random.PRNGKey(0)).params
    true = np.concatenate([(A0 - np.eye(3)).T, B0.T])  # the residual s' - s = [s, a] @ K of mode 0
    wrong_state = np.concatenate([(A0 - np.eye(3)).T + 0.3, B0.T])  # large state error, the right action block
    kernels = jnp.asarray(np.stack([true, wrong_state]), jnp.float32)  # (max_modules = 2, 4, 3)
    params = jax.tree_util.tree_map(lambda x: kernels if x.ndim == 3 else jnp.zeros_like(x), p)
    (o, a, n), mode = stream(2, 2, seed=0, block=400, noise=0.0)
    rows = jnp.ones(400, bool)
    r0, _ = map(np.asarray, control_mismatch(det, params, o[:400], a[:400], n[:400], rows))
    r1, b1 = map(np.asarray, control_mismatch(det, params, o[400:], a[400:], n[400:], rows))
    assert r0[0] < 0.02 and r1[0] > 0.95  # mode 0's module: matches mode 0, flipped in mode 1
    np.testing.assert_allclose(b1[0], -2 * B0.T, atol=0.02)  # the action block misses -2 B (what a spawn adds)
    assert r0[1] < 0.05  # a large state error is absorbed by the local [1, s] fit: the action block is right


def test_unknown_number_of_modes_spawns_exactly_the_real_ones():
    det, st, tr, mode = simulate(UNKNOWN.replace(spawn_test="action"), n_modes=3, n_blocks=8, block=3000)
    after = UNKNOWN.warmup_windows * UNKNOWN.window
    acc, _ = matched(tr["active"][after:], mode[after:], det.n_modules)
    assert int(np.sum(st.live)) == 3 and acc > 0.95  # 5 slots, 3 modes (one the flipped sign): exactly 3 live


def test_fields_are_checked_and_fingerprint_neutral():
    with pytest.raises(ConfigError, match="spawn_test"):
        DetectorConfig(spawn_test="other")
    with pytest.raises(ConfigError, match="action_rho"):
        DetectorConfig(action_rho=1.5)
    with pytest.raises(ConfigError, match="spawn_test"):
        DetectorConfig(spawn_test="action", persistent_buffer=True)
    for bad in ([-1], [2, 2], [True], "2"):
        with pytest.raises(ConfigError, match="action_rows"):
            DetectorConfig(action_rows=bad)
    with pytest.raises(ConfigError, match="action_rows"):
        Detector(3, 1, DetectorConfig(action_rows=(3,)))  # a row the obs doesn't have
    assert DetectorConfig(action_rows=[2]).action_rows == (2,)  # a TOML list
    d = THESIS.to_dict()  # the thesis's detector: its fingerprint as before these fields existed
    old = {
        k: v
        for k, v in d.items()
        if k not in ("spawn_test", "action_rho", "action_rows", "action_min_rows", "action_gain_floor")
    }
    assert fingerprint({"detector": d}) == fingerprint({"detector": old})
    assert fingerprint({"detector": THESIS.replace(spawn_test="action").to_dict()}) != fingerprint({"detector": old})
    assert fingerprint({"detector": THESIS.replace(action_rows=(2,)).to_dict()}) != fingerprint({"detector": old})
    assert fingerprint({"detector": DetectorConfig().to_dict()}) != fingerprint({"detector": old})  # the default


def test_action_rows_read_only_the_named_rows():
    """A module whose action response is right in row 2 (the pendulum's thdot) but wrong in row 0 (an artifact
    row): all rows call it wrong, `action_rows = (2,)` calls it right; a wrong row 2 is wrong either way."""
    rng = np.random.default_rng(0)
    o, a = rng.normal(size=(400, 3)).astype(np.float32), rng.uniform(-2, 2, (400, 1)).astype(np.float32)
    g = np.array([0.0, 0.0, 0.002], np.float32)  # the true response: row 2 only, small (a heavy pendulum)
    n = o + a * g
    rows = jnp.ones(400, bool)
    right2 = np.concatenate([np.zeros((3, 3)), [[0.05, 0.0, 0.002]]])  # row 0 wrong (0.05), row 2 right
    wrong2 = np.concatenate([np.zeros((3, 3)), [[0.0, 0.0, 0.1]]])  # row 2 50x too large (a light pendulum)
    rho, k = {}, jnp.asarray(np.stack([right2, wrong2]), jnp.float32)
    for read in ((), (2,)):
        det = Detector(3, 1, DetectorConfig(action_rows=read))
        p = det.init(jax.random.PRNGKey(0)).params
        params = jax.tree_util.tree_map(lambda x: k if x.ndim == 3 else jnp.zeros_like(x), p)
        rho[read], _ = map(np.asarray, control_mismatch(det, params, o, a, n, rows))
    assert rho[()][0] > 0.8 and rho[(2,)][0] < 0.02  # 0.87 under the default floor (0.05), far above action_rho
    assert rho[()][1] > 0.85 and rho[(2,)][1] > 0.85  # 0.90 under the default floor: a flipped sign, far above 0.5


def test_the_gain_floor_keeps_a_barely_responding_mode_explained_by_its_own_module():
    """A heavy pendulum's thdot gain (0.002) learned to within an optimiser step (0.0005, sign-flipped): without the
    floor its own module's rho is about 1 (the ratio of two noise-sized gains); with the floor at 2% of the largest
    live gain (a light mode's 1.0) it is small, while a module 50x off (the pendulum's 1 kg against 50 kg) stays
    unexplained."""
    rng = np.random.default_rng(0)
    o, a = rng.normal(size=(400, 3)).astype(np.float32), rng.uniform(-2, 2, (400, 1)).astype(np.float32)
    n = o + a * np.array([0.0, 0.0, 0.002], np.float32)
    rows, k = jnp.ones(400, bool), []
    for gain in (-0.0005, 0.1, 1.0):  # the heavy mode's module, a medium one, a light one (the masses 50, 1, 0.1)
        k.append(np.concatenate([np.zeros((3, 3)), [[0.0, 0.0, gain]]]))
    k = jnp.asarray(np.stack(k), jnp.float32)
    rho = {}
    for f in (0.0, 0.02):
        det = Detector(3, 1, DetectorConfig(max_modules=3, action_rows=(2,), action_gain_floor=f))
        p = det.init(jax.random.PRNGKey(0)).params
        params = jax.tree_util.tree_map(lambda x: k if x.ndim == 3 else jnp.zeros_like(x), p)
        rho[f], _ = map(np.asarray, control_mismatch(det, params, o, a, n, rows, jnp.ones(3, bool)))
    assert rho[0.0][0] > 0.9 and rho[0.02][0] < 0.75  # its own window: noise without the floor, explained with it
    assert rho[0.0][1] > 0.75 and rho[0.02][1] > 0.75  # the 50x-off module: unexplained either way
    with pytest.raises(ConfigError, match="action_gain_floor"):
        DetectorConfig(action_gain_floor=-0.1)


def test_a_window_shorter_than_action_min_rows_gives_no_verdict():
    """An episode's short tail window (a handful of rows, fewer than the regression's features) neither spawns nor
    switches; the same rows in a window of `action_min_rows` or more do, and 0 tests every window."""
    (o, a, n), _ = stream(2, 2, seed=0, block=400, noise=0.0)
    o1, a1, n1 = o[400:], a[400:], n[400:]  # mode 1: the flipped sign, which module 0 does not explain
    true = np.concatenate([(A0 - np.eye(3)).T, B0.T])

    def after_window(min_rows: int, n_rows: int):
        cfg = DetectorConfig(max_modules=5, warmup_windows=0, window=100, action_min_rows=min_rows)
        det = Detector(3, 1, cfg)
        st = det.init(jax.random.PRNGKey(0))
        k = jnp.broadcast_to(jnp.asarray(true, jnp.float32), (5, 4, 3))
        st = st.replace(params=jax.tree_util.tree_map(lambda x: k if x.ndim == 3 else jnp.zeros_like(x), st.params))
        for i in range(n_rows):
            st = det.observe(st, o1[i], a1[i], n1[i])
        st = det.update(st, jax.random.PRNGKey(1))
        return int(st.active), int(np.sum(st.live)), int(st.window.count)

    assert after_window(50, 8) == (0, 1, 0)  # 8 rows: no verdict (the window still closes and trains module 0)
    assert after_window(0, 8)[1] == 2  # the same 8 rows tested: a spawn
    assert after_window(50, 60)[:2] == (1, 2)  # 60 rows of the flipped sign: the second module spawns
    with pytest.raises(ConfigError, match="action_min_rows"):
        DetectorConfig(action_min_rows=-1)

    # a full window always gives a verdict: with window = 20 < action_min_rows, 20 flipped rows still spawn
    cfg = DetectorConfig(max_modules=5, warmup_windows=0, window=20)
    det = Detector(3, 1, cfg)
    st = det.init(jax.random.PRNGKey(0))
    k = jnp.broadcast_to(jnp.asarray(true, jnp.float32), (5, 4, 3))
    st = st.replace(params=jax.tree_util.tree_map(lambda x: k if x.ndim == 3 else jnp.zeros_like(x), st.params))
    for i in range(20):
        st = det.observe(st, o1[i], a1[i], n1[i])
    st = det.update(st, jax.random.PRNGKey(1))
    assert (int(st.active), int(np.sum(st.live))) == (1, 2)


def test_a_test_episode_judges_its_window_without_learning():
    """`judge` (a test episode's window step): a window the active module does not explain moves the detector to
    the live module that does; no spawn, no parameter changes, the window empties; a short window gives no
    verdict."""
    (o, a, n), _ = stream(2, 2, seed=0, block=400, noise=0.0)
    true = np.concatenate([(A0 - np.eye(3)).T, B0.T])
    flipped = np.concatenate([(A0 - np.eye(3)).T, -B0.T])
    # phi = 1: the per-step rule never switches, so any switch here is the window verdict's
    cfg = DetectorConfig(max_modules=3, warmup_windows=0, window=100, phi=1.0)
    det = Detector(3, 1, cfg)
    st = det.init(jax.random.PRNGKey(0))
    k = jnp.asarray(np.stack([true, flipped, true]), jnp.float32)
    st = st.replace(
        params=jax.tree_util.tree_map(lambda x: k if x.ndim == 3 else jnp.zeros_like(x), st.params),
        live=jnp.array([True, True, False]),
        active=jnp.asarray(1, jnp.int32),
        lam=jnp.array([0.0, 1.0, 0.0]),
    )

    def judged(n_rows: int):
        s = st
        for i in range(n_rows):  # mode 0's rows, which the active (flipped) module does not explain
            s = det.observe(s, o[i], a[i], n[i])
        return det.judge(s)

    out = judged(60)
    assert int(out.active) == 0 and int(out.window.count) == 0 and np.asarray(out.live).tolist() == [True, True, False]
    np.testing.assert_array_equal(np.asarray(out.lam), [1.0, 0.0, 0.0])
    for x, y in zip(jax.tree_util.tree_leaves(out.params), jax.tree_util.tree_leaves(st.params), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))  # nothing learned
    assert int(judged(10).active) == 1  # 10 rows < action_min_rows (30): no verdict
    assert det.judges_in_tests and not Detector(3, 1, THESIS).judges_in_tests
