"""Hand-checkable cases for the host-side metrics (cohac_jax.metrics)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from cohac_jax import metrics as M

# ----------------------------------------------------------------------------------------------
# confusion / matching / accuracy


def test_confusion_counts_and_ignores_negatives():
    pred = [0, 0, 1, 1, 1, -1, 2]
    true = [0, 1, 1, 1, -1, 0, 0]
    c = M.confusion(pred, true)
    # kept pairs: (0,0) (0,1) (1,1) (1,1) (2,0)
    np.testing.assert_array_equal(c, [[1, 1], [0, 2], [1, 0]])
    assert M.confusion(pred, true, n_pred=4, n_true=3).shape == (4, 3)
    with pytest.raises(ValueError):
        M.confusion(pred, true, n_pred=2)


def test_permuted_labels_give_accuracy_one():
    true = np.array([0, 0, 0, 1, 1, 1, 2, 2, 0, 0])
    perm = np.array([1, 2, 0])  # mode 0 -> module 1, mode 1 -> module 2, mode 2 -> module 0
    pred = perm[true]
    mapping = M.match_modules(pred, true)
    np.testing.assert_array_equal(mapping, [2, 0, 1])
    assert M.matched_accuracy(pred, true) == 1.0


def test_constant_detector_on_half_half_trace_is_half():
    true = np.array([0] * 50 + [1] * 50)
    pred = np.zeros(100, dtype=int)
    assert M.matched_accuracy(pred, true) == 0.5
    np.testing.assert_array_equal(M.match_modules(pred, true), [0])  # tie broken, one module, one mode


def test_more_modules_than_modes_leaves_extras_unmatched():
    # modules 0 and 1 both used during mode 0; module 2 during mode 1; module 3 never used
    true = np.array([0, 0, 0, 0, 1, 1, 1])
    pred = np.array([0, 0, 0, 1, 2, 2, 2])
    mapping = M.match_modules(pred, true, n_pred=4)
    np.testing.assert_array_equal(mapping, [0, -1, 1, -1])
    assert M.matched_accuracy(pred, true) == pytest.approx(6 / 7)


def test_fewer_modules_than_modes():
    true = np.array([0, 0, 1, 1, 2, 2, 2])
    pred = np.zeros(7, dtype=int)
    np.testing.assert_array_equal(M.match_modules(pred, true), [2])  # the majority mode
    assert M.matched_accuracy(pred, true) == pytest.approx(3 / 7)


def test_windowed_accuracy_global_vs_per_window():
    # first half: module 0 = mode 0, module 1 = mode 1; second half: the labels flip
    true = np.array([0, 0, 1, 1, 0, 0, 1, 1])
    pred = np.array([0, 0, 1, 1, 1, 1, 0, 0])
    glob = M.matched_accuracy(pred, true, window=4)
    # global matching has a tie (4 vs 4); whichever wins, one window is 1.0 and the other 0.0
    assert sorted(glob.tolist()) == [0.0, 1.0]
    loc = M.matched_accuracy(pred, true, window=4, per_window_matching=True)
    np.testing.assert_array_equal(loc, [1.0, 1.0])
    # trailing partial window is kept; a fixed mapping can be supplied
    acc = M.matched_accuracy(pred, true, window=3, mapping=[0, 1])
    np.testing.assert_allclose(acc, [1.0, 1 / 3, 0.0])
    with pytest.raises(ValueError):
        M.matched_accuracy(pred, true, window=4, per_window_matching=True, mapping=[0, 1])


def test_accuracy_padding_and_no_module():
    true = np.array([0, 0, 1, -1, -1])
    pred = np.array([0, -1, 1, 1, 0])
    # valid steps: 0, 1, 2; step 1 has no module -> wrong
    assert M.matched_accuracy(pred, true) == pytest.approx(2 / 3)
    assert np.isnan(M.matched_accuracy([0, 1], [-1, -1]))


# ----------------------------------------------------------------------------------------------
# switching events


@pytest.mark.parametrize("k", [0, 1, 3])
def test_switch_delay_of_k_steps(k):
    seg = 10
    true = np.repeat([0, 1, 0, 1], seg)
    pred = true.copy()
    for s in (seg, 2 * seg, 3 * seg):  # the detector lags every change by k steps
        pred[s : s + k] = pred[s - 1]
    d = M.switch_delays(pred, true, mapping=[0, 1])
    np.testing.assert_array_equal(d, [k, k, k])
    np.testing.assert_array_equal(M.switch_delays(pred, true), [k, k, k])  # Hungarian finds identity


def test_switch_delay_never_detected_is_inf_and_relabelled():
    true = np.array([0, 0, 0, 1, 1, 1, 0, 0])
    pred = np.array([5, 5, 5, 5, 5, 5, 5, 5])  # one module (id 5) throughout
    d = M.switch_delays(pred, true)  # module 5 -> mode 0 (majority)
    np.testing.assert_array_equal(d, [np.inf, 0.0])
    # late detection in a later segment does not count for an earlier change
    true = np.array([0, 0, 1, 1, 0, 0, 1, 1])
    pred = np.array([0, 0, 0, 0, 0, 0, 0, 1])
    np.testing.assert_array_equal(M.switch_delays(pred, true, mapping=[0, 1]), [np.inf, 0.0, 1.0])
    assert M.switch_delays([0, 0, 0], [1, 1, 1]).size == 0


def test_false_switch_definition():
    true = np.zeros(8, dtype=int)
    blip = np.array([0, 0, 0, 1, 0, 0, 0, 0])
    # away from the right module (false) and back (correct): 1 false switch
    assert M.false_switches(blip, true, mapping=[0, -1]) == 1
    assert M.false_switches(blip, true) == 1  # default matching: module 0 -> mode 0, module 1 unmatched
    # a correct switch after a mode change, even a late one, is not false
    true = np.array([0, 0, 0, 1, 1, 1])
    pred = np.array([0, 0, 0, 0, 1, 1])
    assert M.false_switches(pred, true) == 0
    # switching between two wrong modules is false; so is switching to the wrong mode
    true = np.array([0, 0, 0, 0, 0])
    pred = np.array([0, 1, 2, 0, 0])
    assert M.false_switches(pred, true, mapping=[0, 1, -1]) == 2
    with pytest.raises(ValueError):
        M.false_switches([0, 1], [0, -1])


def test_live_modules():
    assert M.live_modules([0, 0, 3, 3, 1, -1]) == 3
    assert M.live_modules([-1, -1]) == 0
    runs = np.array([[0, 0, 1, 1], [2, 2, 2, 2], [0, 1, 2, -1]])
    np.testing.assert_array_equal(M.live_modules(runs, axis=-1), [2, 1, 3])
    assert M.live_modules(runs) == 3


def test_success_rates():
    s = np.array([[1, 0, 1, 1], [0, 0, np.nan, 1]])
    np.testing.assert_allclose(M.success_rate(s), [0.75, 1 / 3])
    assert M.success_rate([1, 1, 0, 0], axis=None) == 0.5
    mode = np.array([[0, 0, 1, 1], [0, 1, 1, 1]])
    np.testing.assert_allclose(M.success_by_mode(s, mode, 3), [[0.5, 1.0, np.nan], [0.0, 0.5, np.nan]])


# ----------------------------------------------------------------------------------------------
# summaries over seeds


def test_t_interval_matches_scipy():
    x = np.array([0.2, 0.5, 0.4, 0.9, 0.6])
    mean, half = M.t_interval(x)
    lo, hi = stats.t.interval(0.95, df=x.size - 1, loc=x.mean(), scale=stats.sem(x))
    assert mean == pytest.approx(x.mean())
    assert half == pytest.approx((hi - lo) / 2)
    assert mean - half == pytest.approx(lo)
    # 90% is narrower
    assert M.t_interval(x, confidence=0.9)[1] < half


def test_t_interval_axes_nans_and_small_n():
    x = np.array([[1.0, 2.0, np.nan], [3.0, 2.0, 5.0], [5.0, 2.0, np.nan]])  # (seeds, phases)
    mean, half = M.t_interval(x, axis=0)
    np.testing.assert_allclose(mean, [3.0, 2.0, 5.0])
    assert half[0] == pytest.approx(stats.t.ppf(0.975, 2) * 2.0 / np.sqrt(3))
    assert half[1] == 0.0  # identical values
    assert np.isnan(half[2])  # n == 1: no spread estimate -> NaN (not 0)
    m0, h0 = M.t_interval([np.nan, np.nan])
    assert np.isnan(m0) and np.isnan(h0)
    # axis=1 is the transpose
    np.testing.assert_allclose(M.t_interval(x.T, axis=1)[0], mean)


def test_iqm_semantics():
    assert M.iqm(np.arange(1, 9)) == pytest.approx(np.mean([3, 4, 5, 6]))
    x5 = np.array([10.0, 1.0, 3.0, 2.0, 100.0])  # n=5: cut 1 each end -> mean(2, 3, 10)
    assert M.iqm(x5) == pytest.approx(5.0)
    assert M.iqm([1.0, 2.0, 9.0]) == pytest.approx(4.0)  # n<4: plain mean
    rng = np.random.default_rng(1)
    for n in (4, 5, 7, 10, 13):
        x = rng.normal(size=(n, 3))
        np.testing.assert_allclose(M.iqm(x), stats.trim_mean(x, 0.25, axis=0))
        np.testing.assert_allclose(M.iqm(x.T, axis=1), stats.trim_mean(x, 0.25, axis=0))
    # NaNs are dropped first: same as the IQM of the finite values
    assert M.iqm([1, 2, 3, 4, 5, 6, 7, 8, np.nan, np.nan]) == pytest.approx(4.5)
    assert np.isnan(M.iqm([np.nan]))


def test_iqm_bootstrap_contains_point_and_shrinks():
    rng = np.random.default_rng(0)
    small = rng.normal(size=(5, 2))
    big = rng.normal(size=(80, 2))
    p, lo, hi = M.iqm_bootstrap(small, n_boot=1000)
    np.testing.assert_allclose(p, M.iqm(small))
    assert np.all(lo <= p) and np.all(p <= hi)
    pb, lob, hib = M.iqm_bootstrap(big, n_boot=1000)
    assert np.all(lob <= pb) and np.all(pb <= hib)
    assert np.all(hib - lob < hi - lo)
    # deterministic given the seed; scalar output for 1-D input
    a = M.iqm_bootstrap(small[:, 0], n_boot=500, seed=3)
    b = M.iqm_bootstrap(small[:, 0], n_boot=500, seed=3)
    assert a == b and all(isinstance(v, float) for v in a)
    # one run: NaN bounds
    one = M.iqm_bootstrap([0.7])
    assert one[0] == 0.7 and np.isnan(one[1]) and np.isnan(one[2])
    # constant runs: zero-width interval at the value
    assert M.iqm_bootstrap([0.5] * 6, n_boot=200) == (0.5, 0.5, 0.5)
