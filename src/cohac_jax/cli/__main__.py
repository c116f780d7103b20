"""`python -m cohac_jax.cli`: the `cohac` command."""

from cohac_jax.cli.main import main

main()
