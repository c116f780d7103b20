"""The CUSUM detector (`detector.kind = "cusum"`) on synthetic switching linear systems with Gaussian noise, where
its Gaussian models are right, and end to end in a tiny cohac training run (population, checkpoints, resume)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from test_detector import stream as linear_stream  # switching linear systems x' = A_m x + B_m a + noise

from cohac_jax.config import ConfigError, EnvConfig, HacConfig
from cohac_jax.detector.config import DetectorConfig
from cohac_jax.detector.cusum import CusumDetector, CusumHyper, new_mode_theta, threshold
from cohac_jax.experiment import loop
from cohac_jax.experiment import programs as protocol
from cohac_jax.experiment.config import ExperimentConfig, ProtocolConfig

WINDOW, WARMUP, BLOCK, BLOCKS = 250, 8, 2000, 6
T = BLOCK * BLOCKS
CFG = DetectorConfig(kind="cusum", max_modules=4, window=WINDOW, batch_size=25, warmup_windows=WARMUP)
DET = CusumDetector(3, 1, CFG)


def stream(n_modes: int, seed: int):
    """T steps of one trajectory whose mode cycles through `n_modes` every BLOCK steps (noise std 0.01)."""
    (obs, act, nxt), mode = linear_stream(n_modes, BLOCKS, seed, BLOCK)
    return np.stack([obs, np.repeat(act, 3, 1), nxt]).astype(np.float32), mode


@jax.jit
def _run(hp, key, data):
    """One stream under one scan (vmapped over runs): per step the module it was taken with, and live count."""

    def one(hp, key, data):
        def body(carry, x):
            st, key = carry
            key, k = jax.random.split(key)
            used = st.active
            st = DET.maybe_update(DET.observe(st, x[0], x[1, :1], x[2], True), k)
            return (st, key), (used, jnp.sum(st.live))

        k0, k1 = jax.random.split(key)
        (st, _), (active, n_live) = jax.lax.scan(body, (DET.init(k0).replace(hp=hp), k1), jnp.moveaxis(data, 1, 0))
        return active, n_live

    return jax.vmap(one)(hp, key, data)


@pytest.fixture(scope="module")
def runs():
    """Streams of 1, 2 and 3 modes at the default false-alarm rate, and the 1-mode stream at alpha = 0.1 (to
    see the realised rate at all): one compiled program, four runs side by side."""
    cases = [(1, 1e-5), (2, 1e-5), (3, 1e-5), (1, 0.1)]
    data, modes = zip(*(stream(n, seed=n) for n, _ in cases), strict=True)
    hp = jax.tree_util.tree_map(
        lambda *v: jnp.stack(v), *(CusumHyper.of(CFG.replace(cusum_false_alarm=a)) for _, a in cases)
    )
    keys = jax.random.split(jax.random.PRNGKey(0), len(cases))
    active, n_live = _run(hp, keys, jnp.asarray(np.stack(data)))
    return cases, np.asarray(active), np.asarray(n_live), modes


def test_switches_within_a_fraction_of_a_window_on_two_modes(runs):
    _, active, n_live, modes = runs
    a, mode = active[1], modes[1]
    assert n_live[1, -1] == 2  # exactly the real modes, with 4 slots and the number of modes unknown
    module_of = {0: 0, 1: int(a[BLOCK + WINDOW])}
    assert module_of[1] != 0
    for c in range(BLOCK, T, BLOCK):
        want = module_of[int(mode[c])]
        delay = int(np.argmax(a[c:] == want))
        assert a[c + delay] == want and delay <= WINDOW // 5, (c, delay)
        assert np.all(a[c + delay : c + BLOCK] == want)  # and stays: no false switch inside a block
    assert np.mean(a[WARMUP * WINDOW :] == np.vectorize(module_of.get)(mode[WARMUP * WINDOW :])) > 0.99


def test_spawns_one_module_per_mode_when_their_number_is_unknown(runs):
    _, active, n_live, modes = runs
    assert n_live[2, -1] == 3 and n_live[0, -1] == 1
    a, mode = active[2], modes[2]
    # past the first 100 steps of each block, one module throughout; the same for every block of a mode,
    # another for every other mode
    block_module = {}
    for c in range(0, T, BLOCK):
        used = set(a[c + 100 : c + BLOCK].tolist())
        assert len(used) == 1, (c, used)
        block_module.setdefault(int(mode[c]), set()).update(used)
    assert all(len(v) == 1 for v in block_module.values())
    assert len(set.union(*block_module.values())) == 3


def test_false_alarms_stay_below_the_target_rate_on_a_stationary_stream(runs):
    cases, active, _, _ = runs
    steps = T - WARMUP * WINDOW
    rates = {alpha: np.sum(np.diff(active[k]) != 0) / steps for k, (n, alpha) in enumerate(cases) if n == 1}
    assert rates[1e-5] == 0.0
    # the bound of the module docstring holds; with right Gaussian models it is loose (overshoot), but a large
    # target makes alarms happen, so this is no test that cannot fail
    assert 0.0 < rates[0.1] <= 0.1


def test_threshold_and_new_mode_scale():
    assert threshold(4, 1e-5) == pytest.approx(math.log(4e5))
    for c in (1.5, 2.0, 3.0):
        th = new_mode_theta(c)
        assert 0.0 < th < 1.0 and -math.log1p(-th) == pytest.approx(th * c * c, rel=1e-6)
        # E[exp(theta * 0.5 * (z^2 - c^2))] = 1 for z ~ N(0, 1) (one dimension suffices: the factors multiply)
        z = np.linspace(-1, 1, 400_001) * 12 / math.sqrt(1 - th)  # the integrand's width is 1 / sqrt(1 - theta)
        integrand = np.exp(-0.5 * z * z + th * 0.5 * (z * z - c * c)) / math.sqrt(2 * math.pi)
        assert np.trapezoid(integrand, z) == pytest.approx(1.0, rel=1e-3)
    assert new_mode_theta(2.0) == pytest.approx(0.98, abs=0.005)


@pytest.mark.parametrize(
    "field,value",
    [("kind", "bayes"), ("cusum_false_alarm", 0.0), ("cusum_new_sigmas", 1.0), ("cusum_settle_windows", -1)],
)
def test_config_errors_name_the_field(field, value):
    with pytest.raises(ConfigError, match=field):
        DetectorConfig(**{field: value})


def _tiny(episodes=4, **det):
    return ExperimentConfig(
        agent="cohac",
        env=EnvConfig(modes="torque_sign", max_actions=40, switch_every=2),
        hac=HacConfig(levels=2, horizon=7, hidden=(16,), batch_size=32, updates_per_episode=2, buffer_episodes=3),
        detector=DetectorConfig(
            kind="cusum", max_modules=3, window=15, batch_size=10, warmup_windows=1, cusum_settle_windows=1, **det
        ),
        protocol=ProtocolConfig(episodes=episodes, test_every=2, test_episodes_per_mode=1, chunk_episodes=2),
        seeds=(0,),
        moduled_level=1,
        population=({"detector.cusum_false_alarm": 1e-5}, {"detector.cusum_false_alarm": 0.3}),
    )


def test_cohac_trains_with_it_and_resumes_from_a_checkpoint(tmp_path):
    """A tiny cohac run (moduled level 1, a population of two false-alarm rates: one program) writes the
    detector's windows; interrupted after a chunk and resumed, it equals the uninterrupted run."""
    cfg = _tiny()
    agent = protocol.build_agent(cfg)
    assert isinstance(agent.detector, CusumDetector)
    ref = loop.run(cfg, out=str(tmp_path / "ref"), progress=False)
    h = np.asarray(ref["state"].tracker.hp.h)
    assert h[0] == pytest.approx(threshold(3, 1e-5)) and h[1] == pytest.approx(threshold(3, 0.3))
    w = ref["windows"]
    assert len(w) > 0 and {"active", "loss", "n_live", "spawned", "switches"} <= set(w.columns)
    assert "detector_matched_accuracy" in ref["summary"]

    def stop(k, chunk, m):
        if k == 1:
            raise KeyboardInterrupt

    out = str(tmp_path / "cut")
    with pytest.raises(KeyboardInterrupt):
        loop.run(cfg, out=out, progress=False, on_chunk=stop)
    res = loop.run(cfg, out=out, resume=True, progress=False)
    for table in ("tests", "train", "windows"):
        pd.testing.assert_frame_equal(
            ref[table].reset_index(drop=True), res[table].reset_index(drop=True), check_dtype=False
        )
