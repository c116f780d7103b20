import gc
import json
import logging
import os
import resource

import pytest

# Persistent compilation cache: repeated test runs skip most XLA compiles.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
# XLA's CPU backend spends most of a test's time optimising the compiled program (LLVM), not running it: a tiny
# CoHAC run is ~96 CPU-s at the default level and ~40% of that without the backend's optimisations. The tests
# check what the programs compute, which the backend's optimisation level does not change beyond rounding, so
# the suite (and the processes it starts, through the environment) compiles unoptimised. The exception are the
# tests that compare bits with digests recorded at the default level (BIT_EXACT_MODULES below).
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

# modules whose tests compare results bit for bit with digests recorded at XLA's default optimisation level
BIT_EXACT_MODULES = ("test_step_identical",)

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


@pytest.fixture(autouse=True, scope="module")
def _default_xla_optimisation_for_bit_exact_modules(request):
    """The bit-exact modules compile at XLA's default level. The flag is read at each compile but is no part of
    the jit caches' keys, so the caches are dropped on the way in and out; the persistent cache's key does hold it."""
    if request.module.__name__ not in BIT_EXACT_MODULES:
        yield
        return
    previous = jax.config.values["jax_disable_most_optimizations"]
    free_compiled_programs()
    jax.config.update("jax_disable_most_optimizations", False)
    try:
        yield
    finally:
        free_compiled_programs()
        jax.config.update("jax_disable_most_optimizations", previous)


# CPU seconds per test module in a whole-suite run (the controller's summary below, written to this file by
# `COHAC_TEST_COSTS_OUT=tests/data/module_cpu_s.json make test`): the order in which the workers take the modules.
COSTS_PATH = os.path.join(os.path.dirname(__file__), "data", "module_cpu_s.json")


def _module_costs() -> dict[str, float]:
    try:
        with open(COSTS_PATH) as f:
            return {os.path.basename(k): v["cpu_s"] for k, v in json.load(f).items() if k.startswith("tests/")}
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def pytest_configure(config):
    # xdist's default reorders work units by their number of tests; the order set below is by cost instead
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


# Modules that compile the same programs (the same tiny configs, on purpose) run on one worker, one after another
# in this order: the first compiles a program, the later ones find it in the worker's jit caches (or, where the
# caches were dropped, on disk: a disk-cache hit still pays tracing and lowering), their child processes on disk.
# Apart, two workers would compile the same program at the same time, neither finding it on disk.
SHARED_WORKER: tuple[tuple[str, ...], ...] = (
    # quick-smoke's cohac and hac, alone (2 runs) and as 2-setting populations (4 runs); search and CLI workers
    ("test_api", "test_search", "test_cli", "test_render", "test_cpu_sweep"),
    # main-smoke's agents: test_agents trains them in-process, `cohac run --smoke`'s agent processes load them;
    # test_protocol's tiny runs (main-smoke's agents in other protocols) and the modules that reuse them
    (
        "test_agents",
        "test_grid",  # its in-process runs: main-smoke's hac (test_agents')
        "test_main_job",
        "test_mode_table",
        "test_protocol",
        "test_sharding",
        "test_progress",
        "test_reliability",
    ),
)


def xdist_group_of(module: str) -> tuple[str, int]:
    """The xdist group of a test module's tests, and the module's place in it."""
    for members in SHARED_WORKER:
        if module in members:
            return members[0], members.index(module)
    return module, 0


@pytest.hookimpl(trylast=True)  # after pytest's own reordering by fixture scope, which keeps modules together
def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (`--dist loadgroup`), every test of a module runs on one worker (an xdist group per
    module, or per set of modules in `SHARED_WORKER`): its tests share compiled programs (the same shapes, often
    on purpose) and module-scoped fixtures (a trained run), which a worker builds once. The work goes out
    costliest first (the last measured whole run's CPU seconds per module, summed over a group; a module missing
    from it counts as the costliest), so that no long group starts last while the other worker has nothing to do."""
    costs = _module_costs()
    default = max(costs.values(), default=0.0)
    module_of = {id(item): getattr(getattr(item, "module", None), "__name__", "") for item in items}
    units: dict[str, list] = {}
    unit_modules: dict[str, set[str]] = {}
    place: dict[int, int] = {}
    for item in items:
        name = module_of[id(item)]
        if name:
            unit, place[id(item)] = xdist_group_of(name)
            item.add_marker(pytest.mark.xdist_group(unit))
        else:
            unit, place[id(item)] = item.nodeid, 0
        units.setdefault(unit, []).append(item)
        unit_modules.setdefault(unit, set()).add(name)
    unit_cost = {u: sum(costs.get(f"{m}.py", default) for m in ms) for u, ms in unit_modules.items()}
    order = sorted(units, key=lambda u: -unit_cost[u])  # stable: collection order among equals
    items[:] = [item for unit in order for item in sorted(units[unit], key=lambda it: place[id(it)])]


# The suite must end under 15 minutes on the 2-core CI machine; a test (its share of a module's fixture included)
# above this is listed at the end of the run as one to trim. A report, not an assertion: wall times depend on load.
SLOW_TEST_S = 60.0
_TEST_S: dict[str, float] = {}  # test -> setup + call + teardown seconds (under xdist: the controller's view)


# Per test module: CPU seconds of its tests (this process and its waited-for children: subprocess tests pay JAX
# import and compiles in a child), and of this process's XLA compiles their wall seconds, count and disk-cache hits.
# On the shared machine CPU seconds are a fairer cost than wall time.
_COSTS = ("cpu_s", "compile_s", "compiles", "cache_hits")
_MODULE_COST: dict[str, dict[str, float]] = {}
_TEST_CPU_S: dict[str, float] = {}
_COUNTED = dict.fromkeys(_COSTS[1:], 0.0)  # this process's compiles so far


def _on_duration(event: str, seconds: float, **_) -> None:
    if event == "/jax/core/compile/backend_compile_duration":  # a compile, or its load from the disk cache
        _COUNTED["compile_s"] += seconds
        _COUNTED["compiles"] += 1
        if _COMPILES and "s" not in _COMPILES[-1]:
            _COMPILES[-1]["s"] = round(seconds, 3)


def _on_event(event: str, **_) -> None:
    if event == "/jax/compilation_cache/cache_hits":
        _COUNTED["cache_hits"] += 1


jax.monitoring.register_event_duration_secs_listener(_on_duration)
jax.monitoring.register_event_listener(_on_event)

# `COHAC_TEST_COMPILES_OUT=PATH`: every XLA compile of this process (program name, persistent-cache key, hit or
# miss, compile seconds) with the test it happened in, one JSON line each, to PATH.<worker>.jsonl: a program
# compiled by several tests or modules has one key (how the suite's duplicated compile work was found).
_COMPILES_OUT = os.environ.get("COHAC_TEST_COMPILES_OUT")
_COMPILES: list[dict] = []
_CURRENT_TEST = [""]


class _CompileLog(logging.Handler):
    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        for head, hit in (
            ("Persistent compilation cache hit for '", True),
            ("PERSISTENT COMPILATION CACHE MISS for '", False),
        ):
            if msg.startswith(head):
                name, _, key = msg[len(head) :].partition("' with key ")
                _COMPILES.append({"test": _CURRENT_TEST[0], "name": name, "key": key.strip("'")[-24:], "hit": hit})


if _COMPILES_OUT:
    _log = logging.getLogger("jax._src.compiler")
    _log.setLevel(logging.DEBUG)
    _log.propagate = False
    _log.addHandler(_CompileLog())


def _costs_now() -> dict[str, float]:
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return {"cpu_s": own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime, **_COUNTED}


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Attach each phase's costs (since the previous phase of this process) to its report; under xdist the report
    travels to the controller with them. A module-scoped fixture counts where pytest builds or ends it."""
    outcome = yield
    now = _costs_now()
    mark = getattr(item.session, "_cost_mark", now)
    outcome.get_result().user_properties.extend((k, now[k] - mark[k]) for k in _COSTS)
    item.session._cost_mark = now


def pytest_runtest_setup(item):
    _CURRENT_TEST[0] = item.nodeid
    # the time before the first test (imports, collection) is no test's
    if not hasattr(item.session, "_cost_mark"):
        item.session._cost_mark = _costs_now()


def pytest_runtest_logreport(report):
    _TEST_S[report.nodeid] = _TEST_S.get(report.nodeid, 0.0) + report.duration
    _TEST_CPU_S[report.nodeid] = _TEST_CPU_S.get(report.nodeid, 0.0) + sum(
        v for k, v in report.user_properties if k == "cpu_s"
    )
    row = _MODULE_COST.setdefault(report.nodeid.split("::")[0], dict.fromkeys(_COSTS, 0.0))
    for k, v in report.user_properties:
        if k in row:
            row[k] += v


def _write_compiles() -> None:
    if _COMPILES_OUT and _COMPILES:
        path = f"{_COMPILES_OUT}.{os.environ.get('PYTEST_XDIST_WORKER', 'main')}.jsonl"
        with open(path + ".tmp", "w") as f:
            f.writelines(json.dumps(c) + "\n" for c in _COMPILES)
        os.replace(path + ".tmp", path)


def pytest_sessionfinish(session):
    _write_compiles()  # under xdist the workers' summaries are not printed: each worker writes its own file


def pytest_terminal_summary(terminalreporter):
    if _TEST_S:
        slow = sorted(((s, n) for n, s in _TEST_S.items() if s > SLOW_TEST_S), reverse=True)
        terminalreporter.write_line(
            f"test time: {sum(_TEST_S.values()):.0f} s over {len(_TEST_S)} tests (summed over workers); "
            f"{len(slow)} above the {SLOW_TEST_S:.0f} s budget a test" + "".join(f"\n  {s:6.1f} s {n}" for s, n in slow)
        )
    if _MODULE_COST:
        rows = sorted(_MODULE_COST.items(), key=lambda kv: -kv[1]["cpu_s"])
        total = {k: sum(r[k] for _, r in rows) for k in _COSTS}
        terminalreporter.write_line(
            "test CPU s | this process's compiles: wall s, count, disk-cache hits | module"
            + "".join(
                f"\n  {r['cpu_s']:7.1f} | {r['compile_s']:7.1f} {r['compiles']:5.0f} {r['cache_hits']:5.0f} | {m}"
                for m, r in [*rows, ("all", total)]
            )
        )
        top = sorted(((c, n) for n, c in _TEST_CPU_S.items()), reverse=True)[:15]
        terminalreporter.write_line("costliest tests (CPU s):" + "".join(f"\n  {c:7.1f} {n}" for c, n in top))
        if os.environ.get("COHAC_TEST_COSTS_OUT"):
            path = os.environ["COHAC_TEST_COSTS_OUT"]
            with open(path + ".tmp", "w") as f:
                json.dump(
                    {m: {k: round(v, 1) for k, v in r.items()} for m, r in sorted(_MODULE_COST.items())}, f, indent=1
                )
            os.replace(path + ".tmp", path)
        if os.environ.get("COHAC_TEST_TIMES_OUT"):  # every test's CPU seconds (for finding the costly ones)
            times = os.environ["COHAC_TEST_TIMES_OUT"]
            with open(times + ".tmp", "w") as f:
                json.dump(
                    {n: round(c, 1) for c, n in sorted(((c, n) for n, c in _TEST_CPU_S.items()), reverse=True)},
                    f,
                    indent=1,
                )
            os.replace(times + ".tmp", times)
    if _PEAK_MAPS:
        name, n = max(_PEAK_MAPS.items(), key=lambda kv: kv[1])
        terminalreporter.write_line(
            f"memory maps: at most {n} at a module's end ({name}), now {memory_maps()}; Linux's default limit is 65530"
        )
