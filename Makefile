# Two commands on a fresh machine: `make run` and `make test`. Both bootstrap .venv when it is missing.
SHELL := /bin/bash
# Prefer Python 3.12 (the jax line GPU images carry); fall back to python3 (>= 3.11).
PYTHON ?= $(shell for p in python3.12 $$(ls -d $$HOME/.pyenv/versions/3.12*/bin/python3.12 2>/dev/null) python3.11 python3; do \
            $$p -c 'import sys; assert sys.version_info >= (3, 11)' >/dev/null 2>&1 && { echo $$p; break; }; done)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export JAX_COMPILATION_CACHE_DIR ?= $(CURDIR)/.jax_cache

.PHONY: run test lint venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	@test -n "$(PYTHON)" || { echo "need Python >= 3.11 on PATH"; exit 1; }
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	@touch $(STAMP)

run: $(STAMP)
	$(BIN)/python -m cohac_jax.cli run

# two pytest-xdist workers (the CI machine's 2 cores); tests sharing a module's trained run stay on one worker
test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check src tests experiments

clean:
	rm -rf $(VENV) .jax_cache .pytest_cache

.PHONY: sweep
# make sweep: every preset at full size (GPU expected); make sweep SMOKE=1: the CPU-sized variants.
# make sweep CPU=1 [JOBS=n]: the CPU-size grid in the background at nice 15, resumable (the same
# command continues it); log runs/sweep-cpu/sweep.log, finished tables in docs/results/cpu (docs/RESULTS.md).
# On a new machine (runs/ gone) the jobs whose tables docs/results/cpu holds with the same config count as done.
sweep: $(STAMP)
ifdef CPU
	@mkdir -p runs/sweep-cpu
	@nohup nice -n 15 $(BIN)/cohac sweep --cpu --jobs $(or $(JOBS),1) --out runs/sweep-cpu --collect docs/results/cpu \
	  --figures docs/figures/cpu >> runs/sweep-cpu/sweep.log 2>&1 & echo "sweep pid $$!, log runs/sweep-cpu/sweep.log"
else
	$(BIN)/cohac sweep $(if $(SMOKE),--smoke --jobs 2 --out runs/sweep-smoke,--out runs/sweep)
endif

.PHONY: bench
# make bench: every figure of docs/performance.md (GPU expected; writes runs/bench/bench.json as it goes);
# make bench QUICK=1: the same plan at CPU sizes (about 11 minutes on a 2-core CPU).
bench: $(STAMP)
	$(BIN)/python experiments/gpu_bench.py --out runs/bench $(if $(QUICK),--quick)

.PHONY: grid
# make grid: the thesis's pendulum grid at full size in one job, every agent of every preset at once, one
# thread per compiled program (GPU expected; runs/grid; RESUME=1 continues it). make grid SMOKE=1: the -smoke
# variants, 2 seeds (CPU). fig5_14 is the Ant Reacher: GRID_PRESETS="... fig5_14" adds it.
GRID_PRESETS ?= fig5_3 fig5_5 fig5_6 fig5_9 fig5_11 fig5_12 fig5_13 beyond
grid: $(STAMP)
	$(BIN)/cohac grid $(foreach p,$(GRID_PRESETS),--preset $(p)) \
	  $(if $(SMOKE),--smoke --seeds 2 --out runs/grid-smoke,--seeds 5 --out runs/grid) $(if $(RESUME),--resume)
