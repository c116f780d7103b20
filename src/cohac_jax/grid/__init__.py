"""Many preset agents trained at once on one machine: planning, worker processes, progress, finishing, reports.

`plan` (which jobs, sharing an agent several presets name), `driver` (directories, workers, budget), `worker` (one
process: `python -m cohac_jax.grid.worker`), `status` (progress from the tables), `finish` (figures and the claim
table), `report` (a results table per agent), `claims` (the thesis's claims at CPU size), `cpu_sweep` (the CPU-size
grid, resumable), `precompile` (compiling every program before the jobs start).
"""

from cohac_jax.grid.driver import run_grid
from cohac_jax.grid.plan import Spec, resolve

__all__ = ["resolve", "run_grid", "Spec"]
