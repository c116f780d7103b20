"""Context detector (Algorithms 4.1 / 4.2) on synthetic switching linear systems x' = A_m x + B_m a + noise."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from cohac_jax.config import ConfigError
from cohac_jax.detector.config import THESIS, DetectorConfig
from cohac_jax.detector.tracker import Detector

# Three clearly different modes: mode 1 is mode 0 with the action's sign flipped (as the pendulum's torque_sign
# modes), mode 2 has another A and B. All A have spectral radius < 1, so the driven state stays bounded.
A0 = np.array([[0.9, 0.2, 0.0], [-0.2, 0.9, 0.0], [0.0, 0.1, 0.8]])
B0 = np.array([[0.0], [0.2], [0.5]])
A2 = np.array([[0.7, 0.0, 0.2], [0.0, 0.95, 0.0], [-0.2, 0.0, 0.7]])
B2 = np.array([[0.5], [0.0], [0.2]])
MODES = [(A0, B0), (A0, -B0), (A2, B2)]

WINDOW = 250
# Steps per mode block. ALIGNED: changes fall on window ends (the thesis assumes a window sees one mode).
# STRADDLE: not a multiple of the window, so the window around each change mixes two modes.
ALIGNED, STRADDLE = 12 * WINDOW, 3100
# The library defaults (tuned on the pendulum) except a shorter window and warm-up for short CPU streams.
TEST = dict(window=WINDOW, batch_size=25, lr=3e-3, alpha=0.02, phi=0.2, sigma=0.5, warmup_windows=8)
WARMUP_STEPS = TEST["warmup_windows"] * WINDOW


def stream(n_modes: int, n_blocks: int, seed: int, block: int, noise: float = 0.01):
    """(obs, action, next_obs) of one trajectory whose mode cycles through `n_modes` every `block` steps."""
    rng = np.random.default_rng(seed)
    T = block * n_blocks
    mode = np.repeat(np.arange(n_blocks) % n_modes, block)
    act = rng.uniform(-2.0, 2.0, (T, 1))
    eps = noise * rng.normal(size=(T, 3))
    obs, nxt, x = np.zeros((T, 3)), np.zeros((T, 3)), np.zeros(3)
    for t in range(T):
        A, B = MODES[mode[t]]
        obs[t] = x
        x = A @ x + B @ act[t] + eps[t]
        nxt[t] = x
    return tuple(jnp.asarray(v, jnp.float32) for v in (obs, act, nxt)), mode


def run(det: Detector, key, obs, act, nxt):
    """The whole stream under one scan: observe, then maybe_update. Per step: the active module the step was
    taken with (before observing it), lambdas and live mask after it, and per-window metrics."""

    def body(carry, x):
        st, key = carry
        key, k = jax.random.split(key)
        used = st.active
        st = det.maybe_update(det.observe(st, *x, True), k)
        out = dict(active=used, lam=st.lam, live=st.live, n_windows=st.n_windows, window_loss=st.last_window_loss)
        return (st, key), out

    k0, k1 = jax.random.split(key)
    (st, _), trace = jax.lax.scan(body, (det.init(k0), k1), (obs, act, nxt))
    return st, trace


def matched(pred: np.ndarray, mode: np.ndarray, n_slots: int):
    """Accuracy after the Hungarian matching of modules to modes, and the mode -> module map."""
    conf = np.zeros((n_slots, mode.max() + 1))
    np.add.at(conf, (pred, mode), 1)
    rows, cols = linear_sum_assignment(-conf)
    return conf[rows, cols].sum() / len(pred), dict(zip(cols.tolist(), rows.tolist(), strict=True))


def switch_delays(pred: np.ndarray, mode: np.ndarray, to_module: dict, after: int):
    """Per mode change after `after`: (steps until the matched module is active, first visit of that mode?)."""
    out = []
    for c in np.nonzero(np.diff(mode))[0] + 1:
        if c < after:
            continue
        hit = np.nonzero(pred[c:] == to_module.get(int(mode[c]), -1))[0]
        out.append((int(hit[0]) if len(hit) else len(pred), bool(np.all(mode[:c] != mode[c]))))
    return out


@functools.cache
def compiled(det: Detector):
    return jax.jit(lambda k, o, a, n: run(det, k, o, a, n))


def simulate(cfg: DetectorConfig, n_modes: int, n_blocks: int, block: int, seed: int = 0):
    (o, a, n), mode = stream(n_modes, n_blocks, seed, block)
    det = Detector(3, 1, cfg)
    st, tr = compiled(det)(jax.random.PRNGKey(seed), o, a, n)
    return det, st, jax.tree_util.tree_map(np.asarray, tr), mode


UNKNOWN = THESIS.replace(max_modules=5, known_modes=None, **TEST)


@pytest.fixture(scope="module")
def unknown_two():
    """5 modules allowed, number of modes unknown, 2 real modes (thesis 5.4.1)."""
    return simulate(UNKNOWN, n_modes=2, n_blocks=8, block=ALIGNED)


@pytest.fixture(scope="module")
def unknown_three():
    return simulate(UNKNOWN, n_modes=3, n_blocks=8, block=ALIGNED)  # same shapes: no second compile


@pytest.fixture(scope="module")
def known_three():
    """3 modes, known; windows straddle every change."""
    return simulate(THESIS.replace(max_modules=3, known_modes=3, **TEST), n_modes=3, n_blocks=9, block=STRADDLE)


@pytest.fixture(scope="module")
def known_two():
    """The default 2 slots (thesis's pendulum: torque sign), windows straddle every change."""
    return simulate(THESIS.replace(max_modules=2, **TEST), n_modes=2, n_blocks=8, block=STRADDLE)


CASES = ["unknown_two", "unknown_three", "known_three", "known_two"]


# ----------------------------------------------------------------------------------------------
# Detection quality
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("case, n_modes", [("unknown_two", 2), ("unknown_three", 3)])
def test_unknown_number_of_modes_uses_exactly_the_real_ones(case, n_modes, request):
    _, st, tr, _ = request.getfixturevalue(case)
    assert int(st.live.sum()) == n_modes  # of 5 allowed
    assert np.all(tr["live"][:, n_modes:] == False)  # noqa: E712  (slots fill in order)


@pytest.mark.parametrize("case", CASES)
def test_matched_accuracy_after_warmup(case, request):
    det, st, tr, mode = request.getfixturevalue(case)
    acc, _ = matched(tr["active"][WARMUP_STEPS:], mode[WARMUP_STEPS:], det.cfg.max_modules)
    assert acc >= 0.95, acc  # measured 0.97-0.98
    assert int(st.live.sum()) == mode.max() + 1
    # the active module's window loss ends near the noise floor (0.5 * 3 * 0.01^2 = 1.5e-4)
    assert np.median(tr["window_loss"][-10 * WINDOW :]) < 5e-4


@pytest.mark.parametrize("case", CASES)
def test_switches_to_the_right_module_within_a_bounded_delay(case, request):
    det, _, tr, mode = request.getfixturevalue(case)
    _, to_module = matched(tr["active"][WARMUP_STEPS:], mode[WARMUP_STEPS:], det.cfg.max_modules)
    delays = switch_delays(tr["active"], mode, to_module, WARMUP_STEPS)
    assert len(delays) == len(np.nonzero(np.diff(mode[WARMUP_STEPS:]))[0]) > 0
    for steps, first_visit in delays:
        if first_visit:  # a new module can only appear at a window end: measured 150-250 steps
            assert steps <= 2 * WINDOW, delays
        else:  # an existing module takes over from the per-step scores: measured 46-60 steps
            assert steps <= WINDOW // 2, delays


@pytest.mark.parametrize("case", CASES)
def test_lambdas_are_a_distribution_over_live_modules_at_every_step(case, request):
    _, _, tr, _ = request.getfixturevalue(case)
    lam, live = tr["lam"], tr["live"]
    assert np.all(lam >= 0.0)
    assert np.all(lam[~live] == 0.0)
    np.testing.assert_allclose(lam.sum(axis=1), 1.0, atol=1e-5)
    assert np.all(live[:, 0])  # module 0 never leaves
    assert np.all(np.diff(live.sum(axis=1)) >= 0)  # modules only ever join
    # per-window counter: one update per full window
    assert tr["n_windows"][-1] == len(tr["n_windows"]) // WINDOW


def test_persistent_buffer_and_mlp_variants_run():
    cfg = THESIS.replace(max_modules=3, persistent_buffer=True, buffer_size=2000, hidden=(32, 32), **TEST)
    det, st, tr, mode = simulate(cfg, n_modes=2, n_blocks=4, block=ALIGNED, seed=1)
    assert int(st.buffer.size.sum()) == min(int(st.n_windows) * WINDOW, 2000 * int(st.live.sum()))
    assert int(st.buffer.size[st.live].min()) > 0  # each live module owns transitions
    acc, _ = matched(tr["active"][WARMUP_STEPS:], mode[WARMUP_STEPS:], cfg.max_modules)
    assert acc >= 0.9, acc
    np.testing.assert_allclose(tr["lam"].sum(axis=1), 1.0, atol=1e-5)


# ----------------------------------------------------------------------------------------------
# Mechanics
# ----------------------------------------------------------------------------------------------
def test_init_observe_and_update_mechanics():
    cfg = THESIS.replace(max_modules=3, window=4, batch_size=2, warmup_windows=0)
    det = Detector(3, 1, cfg)
    st = det.init(jax.random.PRNGKey(0))
    assert st.live.tolist() == [True, False, False] and int(st.active) == 0
    assert st.lam.tolist() == [1.0, 0.0, 0.0] and int(st.window.count) == 0
    assert det.n_minibatches == 4
    o, a = jnp.ones(3), jnp.ones(1)

    def same(x, y):
        xs, ys = jax.tree.leaves(x), jax.tree.leaves(y)
        return len(xs) == len(ys) and all(bool(jnp.array_equal(u, v)) for u, v in zip(xs, ys, strict=True))

    assert same(det.observe(st, o, a, o, False), st)  # invalid steps change nothing
    assert same(det.update(st, jax.random.PRNGKey(1)), st)  # nothing to learn from an empty window
    unrecorded = det.observe(st, o, a, 2 * o, True, record=False)  # scores and switches, window untouched
    assert int(unrecorded.window.count) == 0

    for t in range(5):  # the 5th row does not fit: dropped, the window stays full
        st = det.observe(st, o * t, a, o * t + 0.1, True)
        assert int(st.window.count) == min(t + 1, 4)
    assert bool(det.window_full(st))
    np.testing.assert_array_equal(np.asarray(st.window.obs[:, 0]), [0, 1, 2, 3])
    fresh = det.init(jax.random.PRNGKey(0))
    assert same(det.maybe_update(fresh, jax.random.PRNGKey(1)), fresh)  # window not full: nothing
    up = det.update(st, jax.random.PRNGKey(1))
    assert int(up.window.count) == 0 and int(up.n_windows) == 1
    assert not same(up.params, st.params)  # the active module (and maybe a candidate) learned
    np.testing.assert_allclose(float(up.lam[up.live].sum()), 1.0, atol=1e-6)
    if not bool(up.live[1]):  # the candidate in slot 1 either went live or was reset to its initial values
        assert same(jax.tree.map(lambda x: x[1], up.params), jax.tree.map(lambda x: x[1], st.init_params))


def test_scores_are_softmax_of_unit_mean_losses_over_the_mask():
    det = Detector(3, 1, THESIS.replace(max_modules=3, sigma=0.5))
    losses = jnp.array([1.0, 3.0, 100.0])
    mask = jnp.array([True, True, False])
    normed = np.array([0.5, 1.5])  # unit mean over the two live modules
    want = np.exp(-normed / 0.5) / np.exp(-normed / 0.5).sum()
    np.testing.assert_allclose(np.asarray(det.scores(losses, mask)), [*want, 0.0], rtol=1e-6)
    # Huber on the error norm: quadratic inside delta, linear outside
    err = jnp.array([[0.3, 0.4, 0.0], [3.0, 4.0, 0.0]])
    np.testing.assert_allclose(np.asarray(det.huber(err)), [0.5 * 0.25, 1.0 * (5.0 - 0.5)], rtol=1e-6)


# ----------------------------------------------------------------------------------------------
# Batching over runs
# ----------------------------------------------------------------------------------------------
def test_vmap_over_runs_equals_running_alone():
    cfg = THESIS.replace(max_modules=3, **{**TEST, "window": 100, "warmup_windows": 3})
    det = Detector(3, 1, cfg)
    data = [stream(2, 4, seed=s, block=700)[0] for s in range(3)]
    obs, act, nxt = (jnp.stack(x) for x in zip(*data, strict=True))
    keys = jax.random.split(jax.random.PRNGKey(7), 3)
    batched = jax.jit(jax.vmap(lambda k, o, a, n: run(det, k, o, a, n)))(keys, obs, act, nxt)
    single = jax.jit(lambda k, o, a, n: run(det, k, o, a, n))
    for i in range(3):
        alone = single(keys[i], obs[i], act[i], nxt[i])
        np.testing.assert_array_equal(np.asarray(batched[1]["active"][i]), np.asarray(alone[1]["active"]))
        for b, s in zip(jax.tree.leaves(batched), jax.tree.leaves(alone), strict=True):
            np.testing.assert_allclose(np.asarray(b[i]), np.asarray(s), rtol=1e-4, atol=1e-6)


# ----------------------------------------------------------------------------------------------
# Config validation
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "field, value",
    [
        ("max_modules", 0),
        ("known_modes", 3),  # above max_modules = 2
        ("known_modes", 0),
        ("window", 0),
        ("batch_size", 1001),  # above 2 * window: no minibatch per window
        ("lr", 0.0),
        ("alpha", -1),
        ("window_alpha", 1.5),
        ("phi", 2.0),
        ("sigma", 0.0),
        ("delta", -1.0),
        ("warmup_windows", -1),
        ("hidden", (0,)),
        ("persistent_buffer", "yes"),
    ],
)
def test_config_errors_name_the_field(field, value):
    with pytest.raises(ConfigError, match=rf"DetectorConfig\.{field} = "):
        DetectorConfig(**{field: value})


def test_config_messages_and_buffer_size():
    with pytest.raises(ValueError, match=r"DetectorConfig\.alpha = -1 is invalid: allowed a number in \[0\.0, 1\.0\]"):
        DetectorConfig(alpha=-1)
    with pytest.raises(ConfigError, match=r"DetectorConfig\.buffer_size = 10 "):
        DetectorConfig(persistent_buffer=True, window=100, batch_size=10, buffer_size=10)
    cfg = DetectorConfig(hidden=[64, 64])
    assert cfg.hidden == (64, 64) and cfg.spawn_cap == 2
    assert dataclasses.replace(cfg, known_modes=1).spawn_cap == 1
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.window = 3


def test_the_state_keeps_the_structure_that_existing_checkpoints_were_written_from():
    """orbax restores a checkpoint only into the tree structure it was written from, None nodes included: a field
    added to `DetectorState` would make every checkpoint written before it unrestorable (`--resume`, trained
    policies). Per-run data of a new kind goes in a subclass, as a mixed population's window test does."""
    from cohac_jax.detector.tracker import DetectorState, MixedDetectorState

    fields = [f.name for f in dataclasses.fields(DetectorState)]
    assert fields == [
        "params",
        "opt_state",
        "init_params",
        "live",
        "active",
        "lam",
        "window",
        "buffer",
        "n_windows",
        "last_window_active",
        "last_window_loss",
        "last_window_losses",
        "last_window_n_live",
        "last_window_spawned",
        "loss_scale",
        "hp",
    ]
    assert [f.name for f in dataclasses.fields(MixedDetectorState)] == [*fields, "test"]
