"""The context detector's configuration: `DetectorConfig` (hyper-parameters, readings and their validation) and
`DetectorHyper`, the numeric fields that are traced per run (`HYPER_FIELDS`).

Apart from `detector.tracker` (the tracker's state and algorithm) so that what a config means and accepts reads on its
own, and every config user (experiment config, presets, benchmarks) needs no tracker code.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cohac_jax.config import _Base, _choice, _fail, _float, _int

Array = jax.Array


# ----------------------------------------------------------------------------------------------
# Configuration
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DetectorConfig(_Base):
    """Hyper-parameters of the context detector. Defaults are chosen for the pendulum: obs
    [cos th, sin th, thdot], 1-d torque in [-2, 2], 0.02 s per action, modes switch every 200 episodes
    (at least about 10^4 primitive steps once episodes are short, 2 * 10^5 while they last 1000 steps).
    The window test is the action-response test on the env's action-response rows (`spawn_test`, `action_rows`);
    `THESIS` below is the thesis's detector, which the presets that reproduce the thesis pin."""

    # Static number of module slots. The thesis's known-modes pendulum has 2 modes (torque sign).
    max_modules: int = 2
    # None: number of modes unknown, a candidate every window while fewer than max_modules are live
    # (thesis 5.4.1). An int m: stop spawning at m live modules.
    known_modes: int | None = None
    # n primitive transitions per window: much shorter than a mode block (>= 10^4 steps) so a window almost
    # always sees one mode, and half of a 1000-step early episode so modules get 2 updates per episode.
    window: int = 500
    # TrainModule minibatch; 2 * window / batch_size = 40 Adam steps per trained module per window.
    batch_size: int = 25
    # Adam step size. The tension: a fresh candidate must fit one window well enough to beat the stale module
    # of the previous mode, while the established modules must settle near their floor. Measured on
    # random-action pendulum streams (modes every 20 episodes): with 1e-2 the global linear modules stay
    # jitter-limited (window loss ~1.6e-4) and candidates fitted to one window beat them inside a mode, so
    # with 5 allowed and 2 real modes 3-5 go live; 3e-3 and 1e-3 give exactly 2 and 99.5% matched accuracy.
    # The 3-mode mass set is harder: with these defaults masses 1 and 50 share a module (2 live, 70%);
    # sigma = 0.2 with batch_size = 10 finds all 3 (93%), but then 1 of 3 torque-sign runs with 5 allowed
    # spawned a third module. (Those streams had windows aligned with episodes; see `Detector.update`.)
    lr: float = 3e-3
    # Per-step smoothing of lambda: a time constant of 1 / alpha = 50 steps, 10x shorter than a window, long
    # enough to average over the steps where torque is near 0 and all modules predict alike.
    alpha: float = 0.02
    # Smoothing of lambda at the window step (1: the window score replaces lambda; see `detector.tracker`'s docstring).
    window_alpha: float = 1.0
    # Switch margin on lambda (in [0, 1]): the newcomer must lead by 0.2. At the window step with two
    # modules this means a normalised-loss gap d with tanh(d / (2 sigma^2)) > phi, i.e. a candidate must
    # have a loss at least ~20% below the active module's on the same window.
    phi: float = 0.2
    # Softmax temperature on unit-mean losses: with 2 modules, loss 0 vs 2 gives scores 0.98 / 0.02.
    sigma: float = 0.5
    # Huber threshold on the error norm: per-step errors of pendulum predictions are below ~0.5 (thdot
    # changes by at most ~0.6 per step), so this is MSE except on rare outliers (edge states, resets).
    delta: float = 1.0
    # The first module trains alone for 20 windows (10^4 steps, about 10 early episodes, all in mode 0), long
    # enough to converge so that candidates don't split the first mode.
    warmup_windows: int = 20
    # () = linear predictor (the thesis's choice where it did as well as the MLP); e.g. (128, 128, 128).
    hidden: tuple[int, ...] = ()
    # Figure 5.13 variant: every module keeps a ring of the windows assigned to it and trains from it.
    persistent_buffer: bool = False
    # Ring size per module for that variant (100 windows); it rides in the detector state, so keep it modest.
    buffer_size: int = 50_000
    # Readings where the thesis is silent (measured on `cohac detector-bench`; see docs/design.md):
    # per-step scores normalise the losses to unit mean over the live modules at every step ("step"), or by one
    # scalar per window, the live modules' mean loss over the previous window ("window")
    normalise: str = "step"
    # "residual": s' = s + f(s, a); "direct": s' = f(s, a) (the thesis's T_i(s, a) -> s')
    predict: str = "residual"
    # close the window at every episode end too (modes change only between episodes), so no window mixes modes.
    # On by default since the action test became the default (docs/design.md); the thesis's reading: False.
    close_at_episode_end: bool = True
    # Which detector: "softmax" (the thesis's, `detector.tracker`) or "cusum" (a calibrated sequential test of Gaussian
    # next-state models, `detector.cusum`). The cusum_* fields below are read by "cusum" only.
    kind: str = "softmax"
    # Target false alarms per primitive step; the threshold is h = log(max_modules / cusum_false_alarm).
    cusum_false_alarm: float = 1e-5
    # The new-mode alternative: the active module's density moved this many standard deviations (MBCD: 2).
    cusum_new_sigmas: float = 2.0
    # Drift allowance k (nats per step) subtracted from every statistic's increment.
    cusum_drift: float = 0.0
    # Windows a module trains before its density is tested (against others, or as the active one).
    cusum_settle_windows: int = 2
    # Floor on every per-dimension standard deviation (obs units).
    cusum_min_std: float = 1e-3
    # The window step's spawn / switch test (kind "softmax"): "thesis" (a fresh candidate's in-sample window loss),
    # "action" (does the window's response to the action match a module's? `detector.action`; beyond the thesis) or
    # "auto", the default: "action" where it combines (kind "softmax" without persistent_buffer), else "thesis"
    # (`test`). A field's default can't see which other fields the user set, so the fallback is a rule on the
    # resolved config, never a silent change of an explicit choice: "action" with persistent_buffer or cusum is an
    # error. Evidence (docs/design.md, "The default detector"): fig5_3 cohac 0.62 +- 0.62 with "thesis", 0.986 +-
    # 0.037 with "action". Fields added after runs existed: checkpoint.NEUTRAL_FIELDS keeps old fingerprints, and
    # every thesis preset pins the thesis's values in its [detector] table.
    spawn_test: str = "auto"
    # "action": a module explains a window while its control-Jacobian mismatch rho (in [0, 1]) is below this. For two
    # modes whose action responses are k apart, rho = (k - 1) / (k + 1): the torque sign ~1, the masses 1 / 0.1 / 50
    # 0.82 and above, a user's pole lengths 0.5 / 1.0 (k = 4) 0.6. 0.5, with the gain floor 0.05 (below): 0.75
    # passed every pair less than 7x apart, so the pole lengths scored 0.594 on `cohac detector-bench` (seeds
    # 100-119, scripted; one module followed both lengths, retrained on every switch window), 0.960 at 0.5. Under
    # the old floor 0.015, 0.5 cost the masses (0.919, premature spawns in 5 of 20): a 50 kg module's noise-sized
    # gain (4x off, but 0.005 absolute against the 1 kg mode's 0.08) read rho 0.52 on its own windows; the floor
    # 0.05 takes such a mismatch below 0.5 (scripted masses 0.985, as at 0.75). The torque sign (rho ~ 1) and the
    # ant's qvel rows are not near either threshold.
    action_rho: float = 0.5
    # "action": the obs rows rho reads. "env" (default; a string so that TOML and JSON can write it): the env's
    # `action_response_rows` (the pendulum's (2,) = thdot, the ant's 14 qvel rows); () = every row. Why not every
    # row: a linear module's action coefficients in the pendulum's cos/sin rows are artifacts of the state
    # nonlinearity under a state-dependent policy and swamp the response of a 50 kg pendulum (docs/design.md).
    # () is the neutral value (checkpoint.NEUTRAL_FIELDS).
    action_rows: tuple[int, ...] | str = "env"
    # "action": a window with fewer rows than this gives no verdict (no switch, no spawn; the active module still
    # trains on it). Why: a window closed at an episode's end can hold a handful of rows, fewer than the local
    # regression's 1 + obs_dim + action_dim features, and its rho is then noise. On figure 5.11 at the thesis's size
    # (5 slots, NVIDIA H100, 2026-12-25) every one of the 5 spurious spawns in 5 seeds came from such a window, 3-14
    # rows long (the 2nd window of a 503-514-action episode), and they cost mode 1 in 3 of 5 seeds
    # (docs/design.md, "The default detector"). A full window always gives a verdict (the rule reads
    # min(action_min_rows, window)), so a small `window` keeps its test. Why 30 (6 rows per feature on the pendulum),
    # not more: a policy that ends its episodes fast makes every window short, and then no window is tested; on the
    # scripted mass stream (`cohac detector-bench`, seeds 100-119) 15, 20 and 30 score 0.985, 50 scores 0.922.
    # 0 (test every window) is the neutral value.
    action_min_rows: int = 30
    # "action": rho's denominator gains this fraction of the largest live module's action gain ||G|| (0: none). Why:
    # a mode that barely responds to the action (the pendulum's 50 kg: 1/50 of the 1 kg gain) is learned only to
    # within Adam's step, which is larger than that gain, so its module's rho on its own windows swings between 0
    # and 1; the window then goes to another module, which learns the wrong gain. On the fig5_9-cpu policy's mass
    # stream (`cohac detector-bench`, seeds 100-119) 0.015 lifts the matched accuracy from 0.692 to 0.983 (exactly 3
    # modules in 19 of 20 open-arm seeds, from 1); 0.03 merges the 1 kg and 50 kg modes (0.802) under action_rho
    # 0.75, whose rho (0.84) it takes below 0.75. Under action_rho 0.5 the floor must be larger, 0.05 (0.04 and
    # 0.07 score alike on the scripted masses): the 1 kg / 50 kg pair keeps rho 0.66, and the noise-sized 50 kg gain
    # needs about 0.02 x the 1 kg gain to read below 0.5. docs/design.md, "The default detector". 0 is the neutral
    # value.
    action_gain_floor: float = 0.05

    def __post_init__(self) -> None:
        if isinstance(self.hidden, list):
            object.__setattr__(self, "hidden", tuple(self.hidden))
        if isinstance(self.action_rows, list):
            object.__setattr__(self, "action_rows", tuple(self.action_rows))
        _int(self, "max_modules", 1, 64)
        km = self.known_modes
        if km is not None and (not isinstance(km, int) or isinstance(km, bool) or not 1 <= km <= self.max_modules):
            _fail("DetectorConfig", "known_modes", km, f"None or an int in [1, max_modules = {self.max_modules}]")
        _int(self, "window", 1, 10_000_000)
        _int(self, "batch_size", 1, 2 * self.window)
        _float(self, "lr", 0.0, 1.0, lo_open=True)
        _float(self, "alpha", 0.0, 1.0)
        _float(self, "window_alpha", 0.0, 1.0)
        _float(self, "phi", 0.0, 1.0)
        _float(self, "sigma", 0.0, 1e6, lo_open=True)
        _float(self, "delta", 0.0, 1e6, lo_open=True)
        _int(self, "warmup_windows", 0)
        if not (isinstance(self.hidden, tuple) and all(isinstance(h, int) and h > 0 for h in self.hidden)):
            _fail("DetectorConfig", "hidden", self.hidden, "a tuple of positive ints")
        if not isinstance(self.persistent_buffer, bool):
            _fail("DetectorConfig", "persistent_buffer", self.persistent_buffer, "True or False")
        _choice(self, "normalise", ("step", "window"))
        _choice(self, "predict", ("residual", "direct"))
        if not isinstance(self.close_at_episode_end, bool):
            _fail("DetectorConfig", "close_at_episode_end", self.close_at_episode_end, "True or False")
        # checked whether or not the variant is on, so a bad value never waits to surprise a later run
        _int(self, "buffer_size", self.window if self.persistent_buffer else 1, 100_000_000)
        _choice(self, "kind", ("softmax", "cusum"))
        _float(self, "cusum_false_alarm", 0.0, 1.0, lo_open=True, hi_open=True)
        _float(self, "cusum_new_sigmas", 1.0, 100.0, lo_open=True)
        _float(self, "cusum_drift", 0.0, 1e6)
        _int(self, "cusum_settle_windows", 0)
        _float(self, "cusum_min_std", 0.0, 1e6, lo_open=True)
        _choice(self, "spawn_test", ("auto", "thesis", "action"))
        _float(self, "action_rho", 0.0, 1.0, lo_open=True, hi_open=True)
        _int(self, "action_min_rows", 0, 10_000_000)
        _float(self, "action_gain_floor", 0.0, 10.0)
        rows = self.action_rows
        if rows != "env" and not (
            isinstance(rows, tuple)
            and all(isinstance(r, int) and not isinstance(r, bool) and r >= 0 for r in rows)
            and len(set(rows)) == len(rows)
        ):
            _fail(
                "DetectorConfig",
                "action_rows",
                rows,
                "'env' (the env's rows) or a list of distinct non-negative ints (obs rows; [] = all)",
            )
        if self.spawn_test == "action" and not self.action_combines:
            _fail(
                "DetectorConfig",
                "spawn_test",
                self.spawn_test,
                "'thesis' or 'auto' with persistent_buffer or kind != softmax (the action test has no such variant)",
            )

    @property
    def action_combines(self) -> bool:
        """Whether the action test exists for this config: the softmax detector without the persistent buffer."""
        return self.kind == "softmax" and not self.persistent_buffer

    @property
    def test(self) -> str:
        """The window test that runs: `spawn_test`, with "auto" resolved ("action" where it combines, else "thesis")."""
        if self.spawn_test != "auto":
            return self.spawn_test
        return "action" if self.action_combines else "thesis"

    @property
    def spawn_cap(self) -> int:
        """Live modules beyond which no candidate is trained."""
        return self.max_modules if self.known_modes is None else self.known_modes


# The thesis's detector as every run computed it before the action test became the default: what the presets that
# reproduce the thesis pin in their [detector] tables, and the detector section of detector-less agents' canonical
# configs (`experiment.agents.canonical`), so their fingerprints and job keys stay as they were.
THESIS = DetectorConfig(
    spawn_test="thesis",
    close_at_episode_end=False,
    action_rho=0.5,
    action_rows=(),
    action_min_rows=0,
    action_gain_floor=0.0,
)
# The fields in which the default detector differs from THESIS: what a preset's `cohac_action` variant sets over
# its pinned thesis table.
DEFAULT_TEST_FIELDS = (
    "spawn_test",
    "close_at_episode_end",
    "action_rho",
    "action_rows",
    "action_min_rows",
    "action_gain_floor",
)


# ----------------------------------------------------------------------------------------------
# Traced hyper-parameters
# ----------------------------------------------------------------------------------------------
# DetectorConfig fields that are traced per run (a population varies them without recompiling)
HYPER_FIELDS = ("lr", "alpha", "window_alpha", "phi", "sigma", "delta", "warmup_windows")


@struct.dataclass
class DetectorHyper:
    """One run's numeric detector hyper-parameters: float32 scalars in the state, not static config."""

    lr: Array
    alpha: Array
    window_alpha: Array
    phi: Array
    sigma: Array
    delta: Array
    warmup_windows: Array  # int32

    @classmethod
    def of(cls, cfg: DetectorConfig) -> DetectorHyper:
        f = lambda name: jnp.asarray(getattr(cfg, name), jnp.float32)
        return cls(*(f(n) for n in HYPER_FIELDS[:-1]), jnp.asarray(cfg.warmup_windows, jnp.int32))


# ----------------------------------------------------------------------------------------------
# The window test as per-run data (a population that varies it)
# ----------------------------------------------------------------------------------------------
# DetectorConfig fields a population may vary across its runs as data (`WindowTest`): the window test and its
# companions, so that the thesis's detector and the action test train side by side in one program
TEST_FIELDS = DEFAULT_TEST_FIELDS


@struct.dataclass
class WindowTest:
    """One run's window test (`TEST_FIELDS`) as data: set in `DetectorState.test` only when a population varies those
    fields (`Detector.mixed_test`); a single config keeps them static and its state has no such leaves."""

    action: Array  # bool: the action-response test (`DetectorConfig.test == "action"`), else the thesis's
    close: Array  # bool: `close_at_episode_end`
    rho: Array  # float32: `action_rho`
    rows: Array  # float32 (obs_dim,): 1 on the obs rows rho reads (`Detector.action_rows`; every row if empty)
    min_rows: Array  # int32: min(`action_min_rows`, `window`)
    gain_floor: Array  # float32: `action_gain_floor`

    @classmethod
    def of(cls, cfg: DetectorConfig, env_rows: tuple[int, ...], obs_dim: int) -> WindowTest:
        rows = env_rows if cfg.action_rows == "env" else cfg.action_rows
        mask = np.zeros(obs_dim, np.float32) if rows else np.ones(obs_dim, np.float32)
        mask[list(rows)] = 1.0
        return cls(
            action=jnp.asarray(cfg.test == "action"),
            close=jnp.asarray(cfg.close_at_episode_end),
            rho=jnp.asarray(cfg.action_rho, jnp.float32),
            rows=jnp.asarray(mask),
            min_rows=jnp.asarray(min(cfg.action_min_rows, cfg.window), jnp.int32),
            gain_floor=jnp.asarray(cfg.action_gain_floor, jnp.float32),
        )
