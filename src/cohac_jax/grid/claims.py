"""The thesis's claims at CPU size: one markdown row per claim from the -cpu grid's tables.

    python -m cohac_jax.grid.claims docs/results/cpu     # the committed tables of finished agents
    python -m cohac_jax.grid.claims runs/sweep-cpu       # a sweep directory: running agents too

Every number is the final test phase (after 3000 episodes) unless said otherwise: test success over both
(all) modes, mean over the seeds with a 95% t-interval. A claim whose agents have not all finished says
'running' (with the episodes reached and the latest test phase where the tables exist). The verdict rules are
fixed here, before the results, and printed under the table.
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import pandas as pd

from cohac_jax import metrics as M
from cohac_jax import results as R

SWITCH_WINDOW = 20  # episodes before / after a mode change compared in figure 5.5's forgetting measure

RULES = """Verdict rules (fixed before the results):
- fig 5.3: reproduced if cohac >= 0.80 and hac, ddpg and flat_cohac each <= 0.55; partly if cohac's interval
  lies above every baseline's but a threshold fails; else not reproduced.
- fig 5.5: hac's training episode length in the 20 episodes after each mode change minus the 20 before (every
  change, mean per seed, t-interval over seeds). Forgetting aligned with the changes (thesis: none) if the
  interval lies above 0.
- fig 5.6: close if |cohac - oracle| <= 0.10 at the end; slower if cohac's mean over all test phases is below
  the oracle's by more than 0.05.
- fig 5.9: about 70% if |cohac - 0.70| <= 0.10 (the physical ceiling is about 70%, docs/envs.md).
- fig 5.11: reproduced if every seed ends with exactly 2 live modules.
- fig 5.13: the active module's window loss, persistent buffer / ours, in the first and the last 500 episodes;
  reproduced ("initially competitive, later much worse") if the late ratio > 1.5 and > the early ratio.
- fig 5.14: reproduced if onehot <= hac + 0.10 (hac of fig 5.3) and onehot < oracle - 0.10.
- fig 5.12: the linear predictor as good as the MLP if linear >= MLP - 0.10 (success) (the thesis kept linear).
- beyond, middle level: fails as chapter 4 expects if it is <= 0.55 and below cohac's interval.
- beyond, double Q: better / worse / no different from cohac by whether the intervals are disjoint."""


def agent_dir(root: str, preset: str, label: str) -> str | None:
    for name in (preset, preset + "-cpu"):
        d = os.path.join(root, name, label)
        if os.path.exists(os.path.join(d, "config.json")):
            return d
    return None


class Agent:
    """One agent's tables (finished or not) and the numbers the claims use."""

    def __init__(self, root: str, preset: str, label: str):
        self.name = f"{preset}/{label}"
        d = agent_dir(root, preset, label)
        self.data = R.load(d) if d else None
        self.done = bool(self.data and self.data["summary"])

    def episodes(self) -> int:
        tr = self.data["train"] if self.data else pd.DataFrame()
        return int(tr["episode"].max()) + 1 if len(tr) else 0

    def per_run_success(self, phase: int | None = None) -> np.ndarray:
        """Per run: test success over the modes in one phase (default: the last)."""
        t = self.data["tests"]
        phase = t["phase"].max() if phase is None else phase
        return t[t["phase"] == phase].groupby("run")["success"].mean().to_numpy()

    def final(self) -> tuple[float, float]:
        mean, half = M.t_interval(self.per_run_success())
        return float(mean), float(half)

    def auc(self) -> float:
        """Mean test success over every test phase (how fast it learns, not only where it ends)."""
        return float(self.data["tests"].groupby(["phase", "run"])["success"].mean().mean())

    def fmt(self) -> str:
        m, h = self.final()
        return f"{m:.2f} ± {h:.2f}"

    def progress(self) -> str:
        if self.data is None:
            return f"{self.name}: no tables yet"
        t = self.data["tests"]
        last = f", {self.fmt()} after {int(t['after_episodes'].max())}" if len(t) else ""
        return f"{self.name}: {self.episodes()} / {self.data['config']['protocol']['episodes']} episodes{last}"


def _running(agents: list[Agent]) -> tuple[str, str] | None:
    if all(a.done for a in agents):
        return None
    done = [f"{a.name} {a.fmt()} (done)" for a in agents if a.done]  # what is known already, beside what runs
    return "running: " + "; ".join([a.progress() for a in agents if not a.done] + done), "running"


def _above(a: Agent, b: Agent) -> bool:
    (ma, ha), (mb, hb) = a.final(), b.final()
    return ma - ha > mb + hb


def claim_5_3(root: str) -> tuple[str, str]:
    c, *base = (Agent(root, "fig5_3", lbl) for lbl in ("cohac", "hac", "ddpg", "flat_cohac"))
    if r := _running([c, *base]):
        return r
    text = f"cohac {c.fmt()}; " + "; ".join(f"{b.name.split('/')[1]} {b.fmt()}" for b in base)
    ok = c.final()[0] >= 0.80 and all(b.final()[0] <= 0.55 for b in base)
    verdict = "reproduced" if ok else "partly" if all(_above(c, b) for b in base) else "not reproduced"
    return text, verdict


def switch_jumps(train: pd.DataFrame, every: int, window: int = SWITCH_WINDOW) -> np.ndarray:
    """Per run: mean over mode changes of (mean length in the `window` episodes after) - (the `window` before)."""
    out = []
    for _, g in train.groupby("run"):
        length = g.sort_values("episode")["length"].to_numpy()
        changes = range(every, len(length) - window + 1, every)
        out.append(np.mean([length[s : s + window].mean() - length[s - window : s].mean() for s in changes]))
    return np.asarray(out)


def claim_5_5(root: str) -> tuple[str, str]:
    h = Agent(root, "fig5_5", "hac")
    if r := _running([h]):
        return r
    every = h.data["config"]["env"]["switch_every"]
    jump, half = M.t_interval(switch_jumps(h.data["train"], every))
    mean_len, succ = h.data["train"]["length"].mean(), h.data["train"]["success"].mean()
    text = (
        f"length jump at a mode change {jump:+.1f} ± {half:.1f} steps (training: mean length {mean_len:.0f}, "
        f"success {succ:.2f}); final test {h.fmt()}"
    )
    if not np.isfinite(jump - half):
        return text, "not measurable (fewer than 2 seeds or no mode change)"
    if jump - half > 0:
        return text, "forgetting at the mode changes (not as the thesis)"
    return text, "no forgetting (as the thesis)" + (" but hac hardly succeeds: little to forget" if succ < 0.05 else "")


def claim_5_6(root: str) -> tuple[str, str]:
    c, o = Agent(root, "fig5_6", "cohac"), Agent(root, "fig5_6", "oracle")
    if r := _running([c, o]):
        return r
    text = f"cohac {c.fmt()}, oracle {o.fmt()}; mean over test phases {c.auc():.2f} vs {o.auc():.2f}"
    close = abs(c.final()[0] - o.final()[0]) <= 0.10
    slower = c.auc() < o.auc() - 0.05
    return text, f"{'close' if close else 'not close'} at the end, {'slower' if slower else 'not slower'}"


def claim_5_9(root: str) -> tuple[str, str]:
    c, o = Agent(root, "fig5_9", "cohac"), Agent(root, "fig5_9", "oracle")
    if r := _running([c, o]):
        return r
    pm = c.data["summary"]["final_success_per_mode"]
    modes = " / ".join(f"{pm[k]['mean']:.2f}" for k in sorted(pm, key=int))
    text = f"cohac {c.fmt()} (per mode 1 / 0.1 / 50 kg: {modes}), oracle {o.fmt()}"
    return text, "about 70% (reproduced)" if abs(c.final()[0] - 0.70) <= 0.10 else "not about 70%"


def claim_5_11(root: str) -> tuple[str, str]:
    c, o = Agent(root, "fig5_11", "cohac_5modules"), Agent(root, "fig5_11", "oracle")
    if r := _running([c, o]):
        return r
    live = c.data["summary"].get("modules_live_at_end", [])
    acc = c.data["summary"].get("detector_matched_accuracy", {}).get("mean", float("nan"))
    text = f"live modules per seed {live}, matched accuracy {acc:.3f}; cohac {c.fmt()}, oracle {o.fmt()}"
    return text, "reproduced" if live and all(n == 2 for n in live) else "not reproduced"


def loss_by_period(a: Agent, first: bool, episodes: int = 500) -> float:
    w = a.data["windows"]
    last = w["episode"].max()
    sel = w["episode"] < episodes if first else w["episode"] > last - episodes
    return float(w[sel].groupby("run")["loss"].mean().mean())


def claim_5_13(root: str) -> tuple[str, str]:
    c, b = Agent(root, "fig5_13", "cohac"), Agent(root, "fig5_13", "cohac_buffer")
    if r := _running([c, b]):
        return r
    early = loss_by_period(b, True) / loss_by_period(c, True)
    late = loss_by_period(b, False) / loss_by_period(c, False)
    text = f"loss ratio buffer / ours: {early:.2f} early, {late:.2f} late; success ours {c.fmt()}, buffer {b.fmt()}"
    return text, "reproduced" if late > 1.5 and late > early else "not reproduced"


def claim_5_14(root: str) -> tuple[str, str]:
    oh, o, h = Agent(root, "fig5_14", "onehot"), Agent(root, "fig5_14", "oracle"), Agent(root, "fig5_3", "hac")
    if r := _running([oh, o, h]):
        return r
    text = f"onehot {oh.fmt()}, oracle (per-mode actor-critics) {o.fmt()}, hac {h.fmt()}"
    ok = oh.final()[0] <= h.final()[0] + 0.10 and oh.final()[0] < o.final()[0] - 0.10
    return text, "reproduced" if ok else "not reproduced"


def claim_5_12(root: str) -> tuple[str, str]:
    lin, mlp = Agent(root, "fig5_12", "cohac_linear"), Agent(root, "fig5_12", "cohac_mlp")
    if r := _running([lin, mlp]):
        return r
    acc = [a.data["summary"].get("detector_matched_accuracy", {}).get("mean", float("nan")) for a in (lin, mlp)]
    text = f"linear {lin.fmt()} (accuracy {acc[0]:.3f}), MLP {mlp.fmt()} (accuracy {acc[1]:.3f})"
    return text, "linear as good (as the thesis)" if lin.final()[0] >= mlp.final()[0] - 0.10 else "MLP better"


def claim_mid(root: str) -> tuple[str, str]:
    m, c = Agent(root, "beyond", "cohac_mid_level"), Agent(root, "beyond", "cohac")
    if r := _running([m, c]):
        return r
    fails = m.final()[0] <= 0.55 and m.final()[0] < c.final()[0] - c.final()[1]
    return f"middle level {m.fmt()}, cohac {c.fmt()}", "fails as chapter 4 expects" if fails else "does not fail"


def claim_double_q(root: str) -> tuple[str, str]:
    d, c = Agent(root, "beyond", "cohac_double_q"), Agent(root, "beyond", "cohac")
    if r := _running([d, c]):
        return r
    verdict = "better" if _above(d, c) else "worse" if _above(c, d) else "no different (intervals overlap)"
    return f"double Q {d.fmt()}, cohac {c.fmt()}", verdict


CLAIMS = (
    ("cohac solves the 2-mode pendulum; hac, ddpg, flat_cohac stay at or under ~50% (fig 5.3)", claim_5_3),
    ("hac shows no forgetting aligned with the mode changes (fig 5.5)", claim_5_5),
    ("cohac close to the oracle, slower on the pendulum (fig 5.6)", claim_5_6),
    ("3 modes (mass): success about 70% (fig 5.9)", claim_5_9),
    ("5 modules allowed, 2 modes: 2 modules used (fig 5.11)", claim_5_11),
    ("the persistent-buffer detector's loss grows worse (fig 5.13)", claim_5_13),
    ("onehot reaches only hac-like results; per-mode actor-critics do better (fig 5.14, pendulum here)", claim_5_14),
    ("linear detector modules do as well as MLP ones (fig 5.12)", claim_5_12),
    ("(beyond) modules at the middle level fail for a change of the primitive dynamics", claim_mid),
    ("(beyond) clipped double Q against cohac", claim_double_q),
)


def table(root: str) -> str:
    lines = [
        "| thesis claim | measured at CPU size (final test, 5 seeds, mean ± 95% CI) | verdict |",
        "| --- | --- | --- |",
    ]
    for claim, fn in CLAIMS:
        text, verdict = fn(root)
        lines.append(f"| {claim} | {text} | {verdict} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root", help="docs/results/cpu or a sweep directory (runs/sweep-cpu)")
    ap.add_argument("--rules", action="store_true", help="print the verdict rules under the table")
    args = ap.parse_args()
    print(table(args.root))
    if args.rules:
        print("\n" + RULES)


if __name__ == "__main__":
    main()
