"""XLA flags the package sets before JAX starts a backend: GPU runs reproducible from process to process.

Measured (NVIDIA H200, 2026-12-16, `experiments/gpu_determinism.py`,
`docs/results/gpu_h200_2026-12-16/determinism_ant_step/`): two fresh processes training the same fig5_3 cohac run
side by side differed from the first training episode on (a critic loss 0.617788 vs 0.61779195) under XLA's
default GPU kernels, and matched byte for byte in every table with `--xla_gpu_deterministic_ops=true`, at no
measured cost (123 s vs 135 s for the two processes' compile and 100 episodes).
The flag only affects GPU kernels; CPU runs are deterministic either way.

A user who wants XLA's default kernels says so in XLA_FLAGS (`--xla_gpu_deterministic_ops=false`): a flag already
named there is left alone. XLA reads XLA_FLAGS once, when the first backend starts, so this must run before any
JAX computation: `cohac_jax/__init__.py` calls it first, and child processes inherit the environment.
"""

from __future__ import annotations

import os

DEFAULTS = {"xla_gpu_deterministic_ops": "true"}


def with_defaults(flags: str) -> str:
    """`flags` (an XLA_FLAGS value) with every flag of DEFAULTS that it does not name appended."""
    named = {f.lstrip("-").split("=", 1)[0] for f in flags.split()}
    extra = [f"--{k}={v}" for k, v in DEFAULTS.items() if k not in named]
    return " ".join([flags.strip(), *extra]).strip()


def apply() -> None:
    """Set the defaults in this process's XLA_FLAGS (no effect once a JAX backend has started)."""
    os.environ["XLA_FLAGS"] = with_defaults(os.environ.get("XLA_FLAGS", ""))
