import gc
import os

import pytest

# Persistent compilation cache: repeated test runs skip most XLA compiles.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

_PEAK_MAPS: dict[str, int] = {}  # module -> memory maps at its end, before its programs are freed
# Free above this count only: modules share compiled programs (the quick preset's, say), and one module
# adds at most about 17,000 mappings, so the count stays well under 65,530.
_FREE_ABOVE = 25_000


def memory_maps() -> int:
    """This process's count of memory mappings (Linux), -1 where /proc is missing."""
    try:
        with open("/proc/self/maps") as f:
            return sum(1 for _ in f)
    except OSError:
        return -1


def free_compiled_programs() -> None:
    jax.clear_caches()
    gc.collect()


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs(request):
    """Every XLA CPU executable keeps its JIT code in about ten memory mappings of its own, and jit caches
    keep every executable alive. The whole suite in one process compiles thousands of programs and crossed
    Linux's vm.max_map_count (65530) at about 80% of the run, where XLA's next mmap fails and it aborts
    (SIGABRT inside a compile or the cache's serialize). Dropping the jit caches after a module that leaves more
    than `_FREE_ABOVE` mappings frees them."""
    yield
    n = _PEAK_MAPS[request.module.__name__] = memory_maps()
    if n > _FREE_ABOVE or n < 0:
        free_compiled_programs()


def pytest_terminal_summary(terminalreporter):
    if _PEAK_MAPS:
        name, n = max(_PEAK_MAPS.items(), key=lambda kv: kv[1])
        terminalreporter.write_line(
            f"memory maps: at most {n} at a module's end ({name}), now {memory_maps()}; Linux's default limit is 65530"
        )
