"""What the long commands show while they run: the formatter, the bar / plain lines / quiet, the status file."""

import io
import json
import time

import numpy as np
from test_protocol import tiny
from typer.testing import CliRunner

from cohac_jax import progress as P
from cohac_jax.cli.main import app
from cohac_jax.experiment import loop


class _Terminal(io.StringIO):
    """A stream that says it is a terminal (what tqdm draws on), keeping what was written."""

    def isatty(self) -> bool:
        return True


def test_status_parts_show_test_success_per_mode_live_modules_and_train_success():
    # test metrics (n_modes, per_mode, runs): mode 0 solved in 17 of 20 episodes, mode 1 in 8 of 20
    m = {"success": np.stack([np.arange(20).reshape(10, 2) < 17, np.arange(20).reshape(10, 2) < 8])}
    assert P.test_success(m) == [0.85, 0.4]
    assert P.status_parts(P.test_success(m), [2, 2, 3], 0.5) == ["test m0 0.85 m1 0.40", "live 2.3 (2-3)", "train 0.50"]
    assert P.status_parts(live=np.array([2, 2])) == ["live 2"]
    assert P.status_parts() == []


def test_rate_skips_the_compile_interval_and_projects_the_finish():
    r = P.Rate(0, t0=0.0)
    assert r.per_s() is None and r.finish_t(50) is None
    r.add(10, t=10.0)  # the first chunk: compile and 10 episodes
    assert r.per_s() == 1.0  # only one point: from the start
    r.add(30, t=20.0)
    assert r.per_s() == 2.0 and r.finish_t(50) == 30.0  # 20 episodes in the 10 s after the first chunk
    r.add(30, t=30.0)  # a test phase: time passes, no episode
    assert r.per_s() == 1.0 and r.finish_t(50) == 50.0
    r.add(30, t=90.0, skip=True)  # the first test phase, with its compile: its time does not count
    assert r.per_s() == 1.0 and r.finish_t(50) == 110.0
    # a fixed noon, so the finish falls on the same day whenever the suite runs (a finish after midnight shows the date)
    now = time.mktime((2026, 12, 24, 12, 0, 0, 0, 0, -1))
    parts = P.timing_parts(2.0, "ep", now + 105, now)
    assert parts == ["2.0 ep/s", "finish 12:01:45 (in 1m45s)"]
    late = time.mktime((2026, 12, 24, 23, 59, 0, 0, 0, -1))
    assert P.timing_parts(None, "ep", late + 105, late) == ["finish 2026-12-25 00:00 (in 1m45s)"]
    assert P.timing_parts(0.05, "trial", None, now) == ["3.0 trial/min"]
    assert [P.duration(s) for s in (12, 185, 7620)] == ["12s", "3m05s", "2h07m"]


def test_a_terminal_gets_a_bar_a_log_gets_plain_lines_quiet_gets_nothing(tmp_path):
    parts = ["test m0 0.85 m1 0.40", "live 2"]
    tty, log, quiet = _Terminal(), io.StringIO(), io.StringIO()
    status = str(tmp_path / "status.json")
    for f, enabled in ((tty, True), (log, True), (quiet, False)):
        desc = "cohac pendulum/torque_sign x3"
        bar = P.Progress(60, desc, enabled=enabled, file=f, interval_s=3600, status_path=status)
        for done in (20, 40):
            bar.update(done, parts)
        bar.update(40, parts, force=True)  # a test phase: a line now
        bar.update(60, parts)
        bar.close()
    assert "\r" in tty.getvalue() and "test m0 0.85 m1 0.40 | live 2" in tty.getvalue()
    lines = log.getvalue().splitlines()
    assert "\r" not in log.getvalue() and len(lines) == 3  # the first update, the forced one, the last state
    assert "cohac pendulum/torque_sign x3: 60/60 ep (100%) | test m0 0.85 m1 0.40 | live 2" in lines[-1]
    assert "finish " in lines[1] and "finish " not in lines[-1]  # done: no projection
    assert quiet.getvalue() == ""
    st = json.load(open(status))
    assert st["done"] == 60 and st["total"] == 60 and st["parts"] == parts and st["closed"]


def test_a_board_shows_a_row_per_child_from_its_status_file(tmp_path):
    out = io.StringIO()
    board = P.Board(file=out, interval_s=3600)
    board.watch("hac", str(tmp_path / "hac" / P.STATUS_FILE))
    board.refresh()  # the child has not started: no row
    assert out.getvalue() == ""
    path = str(tmp_path / "hac" / P.STATUS_FILE)
    child = P.Progress(30, "hac pendulum/torque_sign x3", enabled=False, status_path=path)
    child.update(10, ["test m0 1.00 m1 0.00"])
    board.refresh()
    board.done("hac")
    assert "hac pendulum/torque_sign x3: 10/30 ep (33%) | test m0 1.00 m1 0.00" in out.getvalue()


def test_a_run_off_a_terminal_writes_plain_lines_with_the_detectors_live_modules(tmp_path, capsys):
    cfg = tiny(chunk=5)  # test_protocol's program
    r = loop.run(cfg, out=str(tmp_path / "run"), progress=True, checkpoint=False)
    err = capsys.readouterr().err
    live = np.asarray(r["state"].tracker.live).sum(axis=1)
    assert "\r" not in err
    lines = [ln for ln in err.splitlines() if "cohac pendulum/torque_sign x2:" in ln]
    assert lines and lines[-1].split("] ", 1)[1].startswith("cohac pendulum/torque_sign x2: 10/10 ep (100%) | test m0")
    assert P.format_live(live) in lines[-1]
    st = json.load(open(tmp_path / "run" / P.STATUS_FILE))
    assert st["done"] == 10 and st["closed"] and st["parts"][0].startswith("test m0 ")
    loop.run(cfg, progress=False)
    assert capsys.readouterr().err == ""


TINY_TOML = """
figure = "-"
title = "test_protocol's tiny config"
agents = ["cohac"]
seeds = [0, 1]
[env]
modes = "torque_sign"
max_actions = 40
switch_every = 3
[hac]
levels = 2
horizon = 20
hidden = [16]
batch_size = 16
updates_per_episode = 2
buffer_episodes = 4
[detector]
max_modules = 2
known_modes = 2
window = 20
[protocol]
episodes = 10
test_every = 5
test_episodes_per_mode = 2
chunk_episodes = 5
"""


def test_the_quiet_flag_prints_no_progress(tmp_path):
    from cohac_jax.experiment import presets

    toml = tmp_path / "tiny.toml"
    toml.write_text(TINY_TOML)
    assert list(presets.get(str(toml)).runs) == [("cohac", tiny(chunk=5))]  # the programs compiled above
    args = ["train", "--preset", str(toml), "--no-checkpoint"]
    for quiet in ("--quiet", "--no-progress"):
        res = CliRunner().invoke(app, [*args, quiet, "--out", str(tmp_path / quiet)])
        assert res.exit_code == 0, res.output
        assert res.stderr == "" and "\r" not in res.output
    res = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "shown")])
    assert res.exit_code == 0, res.output
    assert "cohac pendulum/torque_sign x2: 10/10 ep (100%) | test m0" in res.stderr and "\r" not in res.stderr
