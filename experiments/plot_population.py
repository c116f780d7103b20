"""Test success over training per setting of a population run (experiments/population_run.py), overall and
per mode, one line + 95% band per setting.

    python experiments/plot_population.py DIR --out FILE.png [--title TEXT]
"""

from __future__ import annotations

import argparse
import json

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from cohac_jax import plots as P
from cohac_jax import results as R


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("root")
    ap.add_argument("--out", required=True)
    ap.add_argument("--title", default=None)
    a = ap.parse_args()
    d = R.load(a.root)
    cfg = d["config"]
    population = cfg.get("population") or [{}]
    by_label = {}
    for k, values in enumerate(population):
        label = json.dumps(values) if values else "defaults"
        part = {t: R.of_setting(d[t], k) for t in R.TABLES}
        by_label[label] = {**part, "config": cfg}
    n_modes = P._n_modes(cfg)
    fig = Figure(figsize=(5.2 * (n_modes + 1), 4.0))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, n_modes + 1)
    P.success_over_training(axes[0], by_label, marker="o")
    axes[0].set_title("all modes")
    for m in range(n_modes):
        P.success_over_training(axes[m + 1], by_label, mode=m, legend=False, marker="o")
        axes[m + 1].set_title(f"mode {m}")
    episodes = int(d["train"]["episode"].max()) + 1 if len(d["train"]) else 0
    fig.suptitle(a.title or f"{cfg['agent']}: {len(cfg['seeds'])} seeds, {episodes} training episodes")
    fig.tight_layout()
    fig.savefig(a.out, dpi=110)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
