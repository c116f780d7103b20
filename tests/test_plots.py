"""Figures from small synthetic results directories (no training: the tables are made with pandas)."""

from __future__ import annotations

import json
import logging
import os

import matplotlib.image as mpimg
import numpy as np
import pandas as pd
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from cohac_jax import plots as P
from cohac_jax.plots import detector, forgetting, modes, success

SEEDS = (0, 1, 2)
EPISODES = 80
SWITCH = 20
WINDOW = 50


def make_results(path, agent, n_modes=2, quality=0.8, seed=0, windows=True, aliases=False, max_modules=None):
    """A results directory with the columns protocol.py writes (3 seeds, 4 test phases x n_modes modes)."""
    rng = np.random.default_rng(seed)
    os.makedirs(path, exist_ok=True)
    cfg = {
        "agent": agent,
        "env": {
            "name": "pendulum",
            "modes": {2: "torque_sign", 3: "mass"}.get(n_modes, "torque_sign"),
            "switch_every": SWITCH,
        },
        "protocol": {"episodes": EPISODES, "test_every": 20, "test_episodes_per_mode": 10},
        "detector": {"window": WINDOW, "max_modules": max_modules or n_modes},
        "seeds": list(SEEDS),
    }
    with open(os.path.join(path, "config.json"), "w") as f:
        json.dump(cfg, f)
    tests, train, wins = [], [], []
    perm = rng.permutation(max_modules or n_modes)  # module ids differ from mode ids: matching must undo it
    for run, s in enumerate(SEEDS):
        for phase, after in enumerate(range(0, EPISODES + 1, 20)):
            for m in range(n_modes):
                p = min(1.0, quality * after / EPISODES + rng.uniform(0, 0.15))
                tests.append(
                    dict(
                        chunk=phase,
                        seed=s,
                        run=run,
                        phase=phase,
                        after_episodes=after,
                        mode=m,
                        success=p,
                        mean_length=200 * (1 - p) + rng.uniform(5, 20),
                    )
                )
        step = 0
        for ep in range(EPISODES):
            mode = (ep // SWITCH) % n_modes
            length = int(rng.integers(20, 200) * (1.2 - ep / EPISODES))
            module = int(perm[mode]) if rng.uniform() < quality else int(rng.integers(0, n_modes))
            row = dict(
                chunk=ep // 20,
                seed=s,
                run=run,
                episode=ep,
                length=length,
                success=int(rng.uniform() < 0.5),
                true_mode=mode,
                active_module=module,
            )
            for k in range(max_modules or n_modes):
                row[f"steps_module_{k}"] = length if k == module else 0
            row.update(
                critic_loss_0=rng.uniform(), actor_loss_0=-rng.uniform(), q_mean_0=-rng.uniform(), buffer_0=ep * 100
            )
            train.append(row)
            # windows close every WINDOW primitive steps of the run (they run across episodes)
            n_close = (step + length) // WINDOW - step // WINDOW
            for _ in range(n_close):
                wins.append(
                    dict(
                        chunk=ep // 20,
                        seed=s,
                        run=run,
                        episode=ep,
                        true_mode=mode,
                        active=module,
                        loss=float(np.exp(-ep / 40) + rng.uniform(0.01, 0.05)),
                        n_live=min(n_modes, 1 + ep // 10),
                        spawned=False,
                    )
                )
            step += length
    pd.DataFrame(tests).to_csv(os.path.join(path, "tests.csv"), index=False)
    pd.DataFrame(train).to_csv(os.path.join(path, "train.csv"), index=False)
    w = pd.DataFrame(wins) if windows else pd.DataFrame()
    if aliases and len(w):
        new = {"active": "last_window_active", "loss": "last_window_loss", "n_live": "last_window_n_live"}
        w = w.rename(columns=new)
    w.to_csv(os.path.join(path, "windows.csv"), index=False)
    return path


AGENTS = {  # agent -> (detector windows?, quality)
    "cohac": (True, 0.9),
    "hac": (False, 0.4),
    "ddpg": (False, 0.3),
    "flat_cohac": (True, 0.5),
    "oracle": (False, 1.0),
    "onehot": (False, 0.45),
    "cohac_buffer": (True, 0.5),
    "cohac_linear": (True, 0.9),
    "cohac_mlp": (True, 0.7),
}


@pytest.fixture(scope="module")
def preset(tmp_path_factory):
    root = tmp_path_factory.mktemp("preset")
    for i, (a, (win, q)) in enumerate(AGENTS.items()):
        make_results(root / a, a, quality=q, seed=i, windows=win)
    return str(root)


@pytest.fixture(scope="module")
def preset3(tmp_path_factory):
    root = tmp_path_factory.mktemp("preset3")
    make_results(root / "cohac", "cohac", n_modes=3, quality=0.7, seed=1)
    make_results(root / "oracle", "oracle", n_modes=3, quality=1.0, seed=2, windows=False)
    return str(root)


def check_png(path, shape=None):
    assert os.path.isfile(path), path
    assert os.path.getsize(path) > 5_000
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4)
    if shape is not None:
        assert img.shape[:2] == shape
    else:
        assert img.shape[0] >= 300 and img.shape[1] >= 600
    return img


# ----------------------------------------------------------------------------------------------
# global-step placement


def test_episode_starts_lay_episodes_end_to_end():
    np.testing.assert_array_equal(modes.episode_starts([10, 20, 30]), [0, 10, 30])
    assert modes.episode_starts([]).size == 0


def test_global_steps_one_run_sorted():
    train = pd.DataFrame(
        {
            "run": [0, 1, 0, 0, 1],
            "episode": [2, 0, 0, 1, 1],
            "length": [30, 99, 10, 20, 99],
            "true_mode": [0, 0, 0, 1, 1],
            "active_module": [1, 1, 1, 0, 0],
        }
    )
    g = modes.global_steps(train, run=0)
    np.testing.assert_array_equal(g["episode"], [0, 1, 2])
    np.testing.assert_array_equal(g["start"], [0, 10, 30])
    np.testing.assert_array_equal(g["end"], [10, 30, 60])
    # without active_module the module comes from the steps_module_K argmax
    t2 = train.drop(columns="active_module").assign(steps_module_0=[0, 0, 0, 20, 0], steps_module_1=[30, 0, 10, 0, 0])
    np.testing.assert_array_equal(modes.global_steps(t2, 0)["active_module"], [1, 0, 1])


def test_place_windows_with_and_without_window_size():
    eps = modes.global_steps(pd.DataFrame({"episode": [0, 1, 2], "length": [10, 20, 30], "true_mode": 0}))
    w = pd.DataFrame({"episode": [1, 1, 2, 2], "active": [0, 0, 1, 1]})
    np.testing.assert_allclose(modes.place_windows(w, eps, window=15), [15, 30, 45, 60])
    np.testing.assert_allclose(modes.place_windows(w, eps), [20, 30, 45, 60])  # spread evenly over the episode


def test_trace_segments_matches_modules_to_modes():
    train = pd.DataFrame(
        {"run": 0, "episode": [0, 1, 2], "length": [10, 20, 5], "true_mode": [0, 1, 0], "active_module": [1, 0, 0]}
    )
    seg, mapping = modes.trace_segments(train, run=0)
    assert mapping == {1: 0, 0: 1}  # 10 + 20 agreeing steps beats 5
    np.testing.assert_array_equal(seg["start"], [0, 10, 30])
    np.testing.assert_array_equal(seg["end"], [10, 30, 35])
    np.testing.assert_array_equal(seg["predicted"], [0, 1, 1])
    np.testing.assert_array_equal(seg["wrong"], [False, False, True])
    fig = Figure()
    FigureCanvasAgg(fig)
    info = modes.mode_trace(fig.subplots(), train)
    assert info["accuracy"] == pytest.approx(30 / 35)


def test_trace_segments_from_windows_on_the_step_axis():
    train = pd.DataFrame({"run": 0, "episode": [0, 1, 2], "length": [10, 20, 30], "true_mode": [0, 0, 1]})
    w = pd.DataFrame({"run": 0, "episode": [1, 1, 2, 2], "true_mode": [0, 0, 1, 1], "active": [0, 0, 1, 1]})
    seg, mapping = modes.trace_segments(w, train=train, window=15)
    # breakpoints: episode starts 0, 10, 30; window closes 15, 30, 45, 60
    np.testing.assert_array_equal(seg["start"], [0, 10, 15, 30, 45])
    np.testing.assert_array_equal(seg["end"], [10, 15, 30, 45, 60])
    np.testing.assert_array_equal(seg["module"], [0, 0, 0, 0, 1])  # module 0 acts before the first window
    assert mapping == {0: 0, 1: 1}
    np.testing.assert_array_equal(seg["wrong"], [False, False, False, True, False])


def test_unmatched_modules_get_their_own_rows():
    train = pd.DataFrame(
        {"run": 0, "episode": range(4), "length": 10, "true_mode": [0, 0, 1, 1], "active_module": [3, 3, 0, 4]}
    )
    seg, mapping = modes.trace_segments(train, n_modes=2)
    assert mapping == {3: 0, 0: 1}
    np.testing.assert_array_equal(seg["predicted"], [0, 0, 1, 2])  # module 4: unmatched, drawn at row n_modes


def test_mode_change_markers_count():
    fig = Figure()
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    assert forgetting.mode_change_markers(ax, 200, 3000) == 14
    assert forgetting.mode_change_markers(ax, None, 3000) == 0


# ----------------------------------------------------------------------------------------------
# figures


SUCCESS_LENGTH_SHAPE = (round(4.2 * 110), round(2 * 5.6 * 110))


@pytest.mark.parametrize("fid", ["5.3", "5.4", "5.6", "5.8", "5.14"])
def test_success_length_figures(preset, tmp_path, fid):
    out = P.FIGURES[fid](preset, tmp_path / f"f{fid}.png")
    check_png(out, SUCCESS_LENGTH_SHAPE)


@pytest.mark.parametrize("fid", ["5.5", "5.7", "5.10", "5.11", "5.12", "5.13"])
def test_other_figures(preset, tmp_path, fid):
    check_png(P.FIGURES[fid](preset, tmp_path / f"f{fid}.png"))


def test_fig_5_9_three_modes(preset3, tmp_path):
    img = check_png(success.fig_5_9(preset3, tmp_path / "f59.png"))
    assert img.shape[0] > 800  # two rows of panels


def test_fig_5_11_more_modules_than_modes(tmp_path):
    make_results(tmp_path / "cohac_5modules", "cohac", n_modes=2, max_modules=5, seed=3)
    make_results(tmp_path / "oracle", "oracle", seed=4, windows=False)
    check_png(detector.fig_5_11(str(tmp_path), tmp_path / "out" / "f511.png"))


def test_fig_5_12_grouped_by_env(tmp_path):
    for env in ("pendulum", "ant_reacher"):
        for i, a in enumerate(("cohac_linear", "cohac_mlp")):
            make_results(tmp_path / env / a, a, seed=i)
    img = check_png(detector.fig_5_12(str(tmp_path), tmp_path / "f512.png"))
    assert img.shape[1] > 1500  # two loss panels and the trace


def test_missing_agents_are_skipped(preset, tmp_path, caplog):
    sub = {"cohac": os.path.join(preset, "cohac"), "hac": os.path.join(preset, "hac")}
    with caplog.at_level(logging.WARNING, logger="cohac_jax.plots"):
        out = success.fig_5_3(sub, tmp_path / "partial.png")
    check_png(out, SUCCESS_LENGTH_SHAPE)
    assert "ddpg" in caplog.text and "flat_cohac" in caplog.text
    # an empty directory still gives a (labelled, empty) figure for every id
    empty = tmp_path / "empty"
    empty.mkdir()
    for fid in ("5.3", "5.7", "5.9", "5.12"):
        assert os.path.isfile(P.FIGURES[fid](str(empty), tmp_path / "e" / f"{fid}.png"))


def test_detector_agent_without_windows_and_aliased_columns(tmp_path):
    make_results(tmp_path / "cohac", "cohac", windows=False, seed=5)  # trace falls back to train.csv
    make_results(tmp_path / "cohac_buffer", "cohac_buffer", aliases=True, seed=6)
    check_png(detector.fig_5_13(str(tmp_path), tmp_path / "f513.png"))
    fig = Figure()
    FigureCanvasAgg(fig)
    assert detector.module_loss(fig.subplots(), {"b": str(tmp_path / "cohac_buffer")}) == ["b"]


def test_iqm_statistic(preset, tmp_path):
    check_png(success.fig_5_6(preset, tmp_path / "iqm.png", stat="iqm"), SUCCESS_LENGTH_SHAPE)


def test_draw_all(preset, tmp_path):
    assert [os.path.basename(p) for p in P.draw_all(preset, tmp_path, "fig_5_6")] == ["fig_5_6.png"]
    # generic figure when no preset.json
    (out,) = P.draw_all(preset, tmp_path / "g")
    assert os.path.basename(out) == "success_length.png"
    check_png(out, SUCCESS_LENGTH_SHAPE)
    # preset.json picks the figures
    d = tmp_path / "p"
    make_results(d / "cohac", "cohac")
    make_results(d / "oracle", "oracle", windows=False)
    # as the CLI writes it: one string, comma-separated ids (an unknown id is logged and skipped)
    (d / "preset.json").write_text(json.dumps({"name": "fig5_6", "figure": "5.6,5.7,9.99", "labels": ["cohac"]}))
    paths = P.draw_all(str(d), tmp_path / "o")
    assert [os.path.basename(p) for p in paths] == ["fig_5_6.png", "fig_5_7.png"]
    for p in paths:
        check_png(p)


def test_length_bands_stay_inside_the_action_budget():
    """A 95% t-interval of few runs can reach past the 1000-step budget (or below 0); the band is clipped to
    what an episode can be, the mean line is not touched."""
    tests = pd.DataFrame(
        {
            "phase": [0, 0, 0],
            "after_episodes": [200, 200, 200],
            "run": [0, 1, 2],
            "mode": [0, 0, 0],
            "episode": [0, 0, 0],
            "length": [1000, 1000, 300],
            "success": [0, 0, 1],
        }
    )
    res = {"tests": tests, "config": {"env": {"name": "pendulum"}}}
    fig = Figure()
    ax = fig.subplots()
    success.length_over_training(ax, {"hac": res})
    ys = np.concatenate([p.vertices[:, 1] for c in ax.collections for p in c.get_paths()])
    assert ys.max() <= 1000.0 + 1e-9 and ys.min() >= 0.0
    assert ax.lines[0].get_ydata()[0] == pytest.approx(2300 / 3)


def test_agents_drawn_together_get_distinct_colours(tmp_path):
    # beyond's figure drew cohac and its variants all in cohac's blue (the variant rule)
    labels = ["cohac", "cohac_double_q", "cohac_mid_level", "cohac_other", "hac"]
    runs = {
        a: str(make_results(tmp_path / a, "cohac" if a.startswith("cohac") else a, seed=i))
        for i, a in enumerate(labels)
    }
    fig = Figure()
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    success.success_over_training(ax, runs)
    colours = [line.get_color() for line in ax.get_lines() if not line.get_label().startswith("_")]
    assert len(colours) == len(labels) and len(set(colours)) == len(labels)
    # an agent keeps its own colour beside others, and a variant drawn without its base keeps the base's
    assert P.style._colors(["hac", "cohac"]) == {"hac": "tab:orange", "cohac": "tab:blue"}
    assert P.style._colors(["cohac_other", "hac"])["cohac_other"] == "tab:blue"


@pytest.mark.parametrize("fid", ["5.3", "5.6", "5.9", "5.11", "5.13"])
def test_the_default_detector_is_drawn_beside_the_thesis_detector(tmp_path, monkeypatch, caplog, fid):
    # the presets of these figures run `cohac_action` beside `cohac`: each figure shows both, and one that lacks
    # it names no missing agent for it
    legends: list[str] = []
    save = Figure.savefig

    def spy(fig, *a, **k):
        legends.extend(t.get_text() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().get_texts())
        return save(fig, *a, **k)

    monkeypatch.setattr(Figure, "savefig", spy)
    thesis = {"5.11": "cohac_5modules", "5.13": "cohac_buffer"}.get(fid, "cohac")
    n = 3 if fid == "5.9" else 2
    for i, a in enumerate(dict.fromkeys([thesis, "cohac", "oracle"])):
        make_results(tmp_path / "without" / a, a, n_modes=n, seed=i, windows=a != "oracle", max_modules=None)
    with caplog.at_level(logging.WARNING, logger="cohac_jax.plots"):
        check_png(P.FIGURES[fid](str(tmp_path / "without"), tmp_path / "a.png"))
    assert "cohac_action" not in caplog.text
    assert not any("default detector" in t for t in legends)
    for i, a in enumerate(dict.fromkeys([thesis, "cohac", "oracle", "cohac_action"])):
        make_results(tmp_path / "with" / a, a, n_modes=n, seed=10 + i, windows=a != "oracle")
    check_png(P.FIGURES[fid](str(tmp_path / "with"), tmp_path / "b.png"))
    assert any("default detector" in t for t in legends)


@pytest.mark.parametrize("drift", ["off", "linear"])
def test_the_per_mode_figure_names_the_oracle_by_what_it_is_fed(tmp_path, monkeypatch, drift):
    # under a drift the oracle is fed the position, not a mode
    legends: list[str] = []
    save = Figure.savefig
    monkeypatch.setattr(
        Figure,
        "savefig",
        lambda fig, *a, **k: (
            legends.extend(t.get_text() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().get_texts()),
            save(fig, *a, **k),
        )[1],
    )
    for i, a in enumerate(["cohac", "oracle"]):
        d = make_results(tmp_path / a, a, seed=i, windows=a != "oracle")
        cfg = json.load(open(os.path.join(d, "config.json")))
        cfg["env"]["drift"] = drift
        json.dump(cfg, open(os.path.join(d, "config.json"), "w"))
    check_png(success.fig_per_mode(str(tmp_path), tmp_path / "m.png"))
    want = "Oracle (true position)" if drift != "off" else "Oracle (true mode)"
    assert want in legends and not ({"Oracle (true position)", "Oracle (true mode)"} - {want}) & set(legends)
