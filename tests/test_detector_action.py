"""The action-response window test (`spawn_test = "action"`, detector_action.py) on synthetic linear systems."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_detector import A0, B0, UNKNOWN, matched, simulate, stream

from cohac_jax.checkpoint import fingerprint
from cohac_jax.config import ConfigError
from cohac_jax.detector import Detector, DetectorConfig
from cohac_jax.detector_action import control_mismatch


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
    d = DetectorConfig().to_dict()
    old = {k: v for k, v in d.items() if k not in ("spawn_test", "action_rho")}
    assert fingerprint({"detector": d}) == fingerprint({"detector": old})
    assert fingerprint({"detector": DetectorConfig(spawn_test="action").to_dict()}) != fingerprint({"detector": old})
