"""Hyper-parameter search with Optuna: every batch of trials one compiled population.

`study` (the search and its report), `space` (what a search tunes and the objectives), `workers` (who runs a trial
of a stored study, and requeueing the trials of dead workers).
"""

from cohac_jax.tune.space import OBJECTIVES
from cohac_jax.tune.study import search

__all__ = ["OBJECTIVES", "search"]
