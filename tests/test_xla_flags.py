"""The package's XLA flag defaults (GPU kernels deterministic) and a user's own XLA_FLAGS winning."""

import os

import cohac_jax  # noqa: F401 (importing the package applies the defaults)
from cohac_jax import xla_flags


def test_defaults_are_set_on_import():
    assert "--xla_gpu_deterministic_ops=true" in os.environ["XLA_FLAGS"].split() or (
        "xla_gpu_deterministic_ops" in os.environ["XLA_FLAGS"]  # the user's own setting, left alone
    )


def test_with_defaults_appends_only_unnamed_flags():
    assert xla_flags.with_defaults("") == "--xla_gpu_deterministic_ops=true"
    assert xla_flags.with_defaults("--xla_cpu_foo=1") == "--xla_cpu_foo=1 --xla_gpu_deterministic_ops=true"
    assert xla_flags.with_defaults("--xla_gpu_deterministic_ops=false") == "--xla_gpu_deterministic_ops=false"
    assert xla_flags.with_defaults(" --xla_gpu_deterministic_ops ") == "--xla_gpu_deterministic_ops"
    once = xla_flags.with_defaults("--a=1")
    assert xla_flags.with_defaults(once) == once  # idempotent: child processes inherit the environment


def test_an_instruction_set_cap_in_xla_flags_is_kept_beside_the_defaults():
    # CI's second leg sets --xla_cpu_max_isa=AVX2: the package's defaults join it, the cap kept as given
    merged = xla_flags.with_defaults("--xla_cpu_max_isa=AVX2").split()
    assert merged == ["--xla_cpu_max_isa=AVX2", "--xla_gpu_deterministic_ops=true"]
