"""The `cohac` command line: `main` holds the app and registers the commands of `train`, `sweep`, `search`, `views`
and `bench`; `app` holds what they share. `python -m cohac_jax.cli` runs it.
"""

from cohac_jax.cli.main import main

__all__ = ["main"]
