"""The `cohac` command line: train, sweep, search, plot, presets, and `run` (the main job's default).

The commands' shared helpers are in `cli.app`, the commands in a module per family (`cli.train`, `cli.sweep`,
`cli.search`, `cli.views`, `cli.bench`); this module holds the typer `app`, registers them on it in the order the help
lists them and is the entry point (`cohac`, `python -m cohac_jax.cli`).
"""

from __future__ import annotations

import typer

from cohac_jax.cli.bench import bench, detector_bench
from cohac_jax.cli.search import search_cmd
from cohac_jax.cli.sweep import grid_cmd, sweep
from cohac_jax.cli.train import run, train
from cohac_jax.cli.views import plot, presets_cmd, render_cmd

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="CoHAC and its baselines in JAX: hierarchical RL for environments with hidden modes.",
)

# the order of registration is the order of `cohac --help`
app.command()(train)
app.command()(sweep)
app.command("grid")(grid_cmd)
app.command("search")(search_cmd)
app.command()(plot)
app.command("render")(render_cmd)
app.command("presets")(presets_cmd)
app.command()(bench)
app.command("detector-bench")(detector_bench)
app.command()(run)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
