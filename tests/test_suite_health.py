"""The suite's own health: what the conftest relies on to keep one pytest process alive."""

import jax
import jax.numpy as jnp
import pytest
from conftest import free_compiled_programs, memory_maps


@pytest.mark.skipif(memory_maps() < 0, reason="needs /proc/self/maps (Linux)")
def test_freeing_jit_caches_releases_the_code_of_compiled_programs():
    jax.jit(lambda x: x + 1)(jnp.ones(2)).block_until_ready()  # the process's first compile maps for good
    free_compiled_programs()
    before = memory_maps()
    for i in range(30):  # 30 distinct shapes: 30 executables, each with its own JIT code mappings
        jax.jit(lambda x: jnp.tanh(x @ x.T).sum())(jnp.ones((4 + i, 3))).block_until_ready()
    grown = memory_maps() - before
    assert grown >= 60, f"30 compiles added only {grown} mappings: the premise of the conftest's cleanup changed"
    free_compiled_programs()
    assert memory_maps() - before < grown / 3
