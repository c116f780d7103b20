"""Speed changes to the acting loop keep every result bit for bit (identical where the math is unchanged).

Portable checks, two computations in one process (XLA's CPU backend compiles for the host's instruction set, so
reductions and FMA contraction differ from one CPU to the next, but never between two programs of one process
built from the same operations): several environment steps per loop iteration against one, on tiny runs of
several agents, every leaf of the final training state and of the training and test metrics.

An extra check, where it applies: `tests/data/step_digests.json` holds a digest of every leaf of the same tiny
runs, written by this file at the commit named in it, before the acting loop's speed changes (batched random
draws, packed episode rows, unrolled pendulum substeps, several steps per loop iteration), on the CPU it names:
model (`cpu_id`: vendor, family, model) and instruction-set level (`isa`). It runs only on that CPU model
compiling for that level (the host's features and any `--xla_cpu_max_isa` cap in XLA_FLAGS); elsewhere it is
skipped and says why. The level alone is not enough: XLA tunes its code to the host's model, and on an AMD EPYC
with AVX-512 the recorded commit's own src gives 15 of 135 (hac) and 9 of 129 (cohac) leaves other than the
recording Intel Xeon's, and the same leaves as today's src there (2026-12-24).
`python tests/test_step_identical.py --write --at COMMIT` rewrites it from that commit's `src` (git archive) on
this host. A change that alters the math on purpose regenerates it and says why.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from cohac_jax.config import EnvConfig, HacConfig
from cohac_jax.detector.config import DetectorConfig
from cohac_jax.experiment import programs as protocol
from cohac_jax.experiment.config import ExperimentConfig, ProtocolConfig

PATH = os.path.join(os.path.dirname(__file__), "data", "step_digests.json")
AGENTS = ("hac", "cohac")  # 3-level plain HAC; 2-level cohac with its detector and moduled level


def tiny(agent: str, **hac) -> ExperimentConfig:
    levels = 3 if agent == "hac" else 2
    return ExperimentConfig(
        agent=agent,
        env=EnvConfig(modes="torque_sign", max_actions=60, switch_every=2),
        hac=HacConfig(
            levels=levels,
            horizon=4,
            hidden=(16,),
            batch_size=16,
            updates_per_episode=2,
            buffer_episodes=2,
            **hac,
        ),
        # the detector the digests were recorded with (the thesis's; the library's default changed after them)
        detector=DetectorConfig(
            max_modules=2,
            known_modes=2,
            window=15,
            batch_size=10,
            warmup_windows=1,
            spawn_test="thesis",
            close_at_episode_end=False,
        ),
        protocol=ProtocolConfig(episodes=4, test_every=4, test_episodes_per_mode=2, chunk_episodes=4),
        seeds=(0, 1),
    )


# leaves the state gained after the recorded commit, per agent: path -> the commit that added it (not compared)
ADDED_LEAVES = {
    "cohac": {"state.tracker.loss_scale": "67ca4e1: the detector's window loss scale (detector.normalise = window)"},
}


def leaf_digests(name: str, tree) -> dict[str, str]:
    """Path -> digest of dtype, shape and bytes, for every leaf of `tree` (paths prefixed by `name`)."""
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        a = np.asarray(leaf)
        h = hashlib.sha256(str((a.dtype, a.shape)).encode())
        h.update(a.tobytes())
        out[name + jax.tree_util.keystr(path)] = h.hexdigest()[:16]
    return out


def digests(agent: str, **hac) -> dict[str, str]:
    cfg = tiny(agent, **hac)
    a = protocol.build_agent(cfg)
    state = protocol.init_state(a, cfg)
    modes = np.asarray(protocol.training_modes(cfg))
    state, train_m = protocol.train_chunk(a, cfg.env.modes, 1, state, modes)
    test_m = protocol.test_phase(a, cfg.env.modes, cfg.env.n_modes, 2, False, state, protocol.test_keys(cfg, 0))
    return {**leaf_digests("state", state), **leaf_digests("train", train_m), **leaf_digests("test", test_m)}


# XLA's CPU instruction-set levels, lowest first (the names `--xla_cpu_max_isa` takes), and the /proc/cpuinfo
# flag that marks each
ISA_LEVELS = (("SSE4_2", "sse4_2"), ("AVX", "avx"), ("AVX2", "avx2"), ("AVX512", "avx512f"))


def host_isa(flags: set[str] | None = None, xla_flags: str | None = None) -> str:
    """The instruction-set level XLA compiles for here: the highest of ISA_LEVELS the CPU has, capped by
    `--xla_cpu_max_isa` in XLA_FLAGS (`flags`, `xla_flags`: the host's, read when None)."""
    if flags is None:
        try:
            with open("/proc/cpuinfo") as f:
                line = next((ln for ln in f if ln.startswith("flags")), "")
        except OSError:
            line = ""
        flags = set(line.split(":", 1)[-1].split())
    names = [n for n, _ in ISA_LEVELS]
    level = max((i for i, (_, flag) in enumerate(ISA_LEVELS) if flag in flags), default=-1)
    xla_flags = os.environ.get("XLA_FLAGS", "") if xla_flags is None else xla_flags
    for f in xla_flags.split():
        if f.lstrip("-").startswith("xla_cpu_max_isa="):
            cap = f.split("=", 1)[1].upper()
            # a level XLA knows beyond these (AVX512_VNNI, ...) caps nothing they name
            level = min(level, names.index(cap)) if cap in names else level
    return names[level] if level >= 0 else "unknown"


def cpu_id(cpuinfo: str | None = None) -> str:
    """ "vendor/family/model" of the first CPU of /proc/cpuinfo (`cpuinfo`: its text, the host's when None)."""
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo") as f:
                cpuinfo = f.read()
        except OSError:
            cpuinfo = ""
    fields: dict[str, str] = {}
    for ln in cpuinfo.splitlines():
        k, _, v = ln.partition(":")
        fields.setdefault(k.strip(), v.strip())
    return "/".join(fields.get(k, "?") for k in ("vendor_id", "cpu family", "model"))


def test_cpu_id_names_vendor_family_and_model():
    text = "processor\t: 0\nvendor_id\t: GenuineIntel\ncpu family\t: 6\nmodel\t\t: 167\nmodel name\t: Xeon\n"
    assert cpu_id(text + text.replace("167", "85")) == "GenuineIntel/6/167"  # the first CPU's
    assert cpu_id("") == "?/?/?"


def test_host_isa_reads_features_and_the_xla_cap():
    assert host_isa({"sse4_2", "avx", "avx2", "fma", "avx512f"}, "") == "AVX512"
    assert host_isa({"sse4_2", "avx", "avx2", "fma"}, "") == "AVX2"
    capped = "--xla_gpu_deterministic_ops=true --xla_cpu_max_isa=AVX2"
    assert host_isa({"sse4_2", "avx", "avx2", "avx512f"}, capped) == "AVX2"
    assert host_isa({"sse4_2", "avx", "avx2"}, "--xla_cpu_max_isa=avx512") == "AVX2"  # a cap above the CPU's level
    assert host_isa(set(), "") == "unknown"


@pytest.mark.parametrize("agent", AGENTS)
def test_several_steps_per_loop_iteration_are_bit_identical_to_one(agent):
    # a finished run stands still, so the extra steps at an episode's end change nothing
    one, three = digests(agent, steps_per_iteration=1), digests(agent, steps_per_iteration=3)
    assert sorted(one) == sorted(three), "leaves added or lost"
    differ = [p for p in one if one[p] != three[p]]
    assert not differ, f"{len(differ)} of {len(one)} leaves differ between 3 steps per iteration and 1: {differ[:6]}"


@pytest.mark.parametrize(("agent", "steps_per_iteration"), [("hac", 1), ("cohac", 1), ("cohac", 3)])
def test_training_and_testing_are_bit_identical_to_the_recorded_digests(agent, steps_per_iteration):
    with open(PATH) as f:
        record = json.load(f)
    if record["jax"] != jax.__version__:
        pytest.skip(f"the digests were recorded with jax {record['jax']}, this is {jax.__version__}: another compiler")
    if (cpu_id(), host_isa()) != (record["cpu_id"], record["isa"]):
        pytest.skip(
            f"the digests were recorded on {record['cpu_id']} ({record['cpu']}) compiling for {record['isa']}; this "
            f"host is {cpu_id()} compiling for {host_isa()}: XLA's CPU code, and so the bits, differ between CPU "
            "models (the in-process checks above still ran)"
        )
    want = record["digests"][agent]
    got = digests(agent, steps_per_iteration=steps_per_iteration)
    assert sorted(set(got) - set(want)) == sorted(ADDED_LEAVES.get(agent, {})), "leaves added or lost"
    differ = [p for p in want if got.get(p) != want[p]]
    assert not differ, f"{len(differ)} of {len(want)} leaves differ from the recorded commit's: {differ[:6]}"


def test_matmul_precision_is_validated_and_reaches_the_compiled_program():
    from cohac_jax.config import ConfigError
    from cohac_jax.hac import structure

    with pytest.raises(ConfigError, match="matmul_precision"):
        HacConfig(matmul_precision="fp16")
    with pytest.raises(ConfigError, match="steps_per_iteration"):
        HacConfig(steps_per_iteration=0)
    assert structure.matmul_precision(HacConfig()) == structure.MATMUL_DEFAULTS[jax.default_backend()]
    cfg = tiny("hac", matmul_precision="bfloat16")
    a = protocol.build_agent(cfg)
    state = jax.eval_shape(lambda: protocol.init_state(a, cfg))  # lowering needs the state's shapes only
    modes = np.asarray(protocol.training_modes(cfg))[:, :1]
    text = protocol.train_chunk.lower(a, cfg.env.modes, 1, state, modes).as_text()
    # every matmul of the program (acting, updates) carries the bfloat16 algorithm
    dots = [ln for ln in text.splitlines() if "stablehlo.dot_general" in ln]
    assert dots and all("lhs_precision_type = bf16" in ln for ln in dots)


def _write(commit: str) -> None:
    import platform

    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), "")
    out = {
        "commit": commit,
        "jax": jax.__version__,
        "cpu_id": cpu_id(),
        "isa": host_isa(),
        "cpu": f"{cpu or platform.processor()} ({platform.machine()})",
        "digests": {a: digests(a) for a in AGENTS},
    }
    with open(PATH + ".tmp", "w") as f:
        json.dump(out, f, indent=1)
    os.replace(PATH + ".tmp", PATH)


def _write_at(commit: str) -> None:
    """Run `_write` in a subprocess on `commit`'s src (its package, this file's harness)."""
    import tempfile

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    git = lambda *a: subprocess.run(["git", "-C", root, *a], check=True, capture_output=True).stdout
    commit = git("rev-parse", commit).decode().strip()
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run(["tar", "-x", "-C", tmp], input=git("archive", commit, "src"), check=True)
        env = {**os.environ, "PYTHONPATH": os.path.join(tmp, "src")}
        subprocess.run([sys.executable, os.path.abspath(__file__), "--write-as", commit], env=env, check=True)


if __name__ == "__main__":
    if sys.argv[1:2] == ["--write"]:
        # --write: this checkout's code; --write --at COMMIT: that commit's code (the reference before a speed change)
        if sys.argv[2:3] == ["--at"]:
            _write_at(sys.argv[3])
        else:
            _write(subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip())
    elif sys.argv[1:2] == ["--write-as"]:
        _write(sys.argv[2])
