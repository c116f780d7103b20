"""Test success over training per setting of a population run (experiments/population_run.py), overall and
per mode, one line + 95% band per setting.

    python experiments/plot_population.py DIR --out FILE.png [--title TEXT] [--settings 0,2] [--add LABEL=DIR ...]

`--settings` keeps only those settings of DIR's population; `--add` draws another results directory beside
them (a plain `cohac train` agent directory, e.g. a variant trained with the same seeds and protocol).
"""

from __future__ import annotations

import argparse
import json

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from cohac_jax import results as R
from cohac_jax.plots import data, success


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("root")
    ap.add_argument("--out", required=True)
    ap.add_argument("--title", default=None)
    ap.add_argument("--settings", default=None, help="comma-separated setting indices of DIR (default: all)")
    ap.add_argument("--add", action="append", default=[], help="LABEL=DIR: another results directory beside")
    a = ap.parse_args()
    d = R.load(a.root)
    cfg = d["config"]
    population = cfg.get("population") or [{}]
    by_label = {}
    keep = None if a.settings is None else {int(k) for k in a.settings.split(",")}
    for k, values in enumerate(population):
        if keep is not None and k not in keep:
            continue
        label = json.dumps(values) if values else "defaults"
        part = {t: R.of_setting(d[t], k) for t in R.TABLES}
        by_label[label] = {**part, "config": cfg}
    for spec in a.add:
        label, _, path = spec.partition("=")
        if not path:
            raise SystemExit(f"--add {spec!r}: expected LABEL=DIR")
        by_label[label] = R.load(path)
    n_modes = data._n_modes(cfg)
    fig = Figure(figsize=(5.2 * (n_modes + 1), 4.0))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, n_modes + 1)
    success.success_over_training(axes[0], by_label, marker="o")
    axes[0].set_title("all modes")
    for m in range(n_modes):
        success.success_over_training(axes[m + 1], by_label, mode=m, legend=False, marker="o")
        axes[m + 1].set_title(f"mode {m}")
    episodes = int(d["train"]["episode"].max()) + 1 if len(d["train"]) else 0
    fig.suptitle(a.title or f"{cfg['agent']}: {len(cfg['seeds'])} seeds, {episodes} training episodes")
    fig.tight_layout()
    fig.savefig(a.out, dpi=110)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
