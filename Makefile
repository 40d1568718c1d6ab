# `make demo` and `make test` (also: test-fast, lint, docs, bench, bench-study, gpu-check,
# clean-venv). Each creates .venv if missing and installs the project (clean-venv removes it).
# CUDA users: make demo TORCH_SPEC="torch==2.13.0 --index-url https://download.pytorch.org/whl/cu128"
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
STAMP := $(VENV)/.mspp-installed
PYTEST_ARGS ?=
TEST_WORKERS ?= 2
# Where `make bench` and `make bench-study` write their JSON (and the study its run folders).
BENCH_OUT ?= bench-results

.PHONY: demo test test-fast install lint docs bench bench-study gpu-check clean-venv

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q $(TORCH_SPEC)
	$(BIN)/python -m pip install -q -e ".[dev,ray]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(BIN)/python -m mspp_torchrl.demo

lint: $(STAMP)
	$(BIN)/ruff check mspp_torchrl tests benchmarks examples

docs: $(STAMP)
	$(BIN)/mkdocs build --strict --site-dir .site

# The suite runs in TEST_WORKERS pytest-xdist processes (one test file each at a time, so a
# file's module fixtures are built once), one torch thread each: 2 workers on 2 cores.
test: $(STAMP)
	$(BIN)/ruff check mspp_torchrl tests benchmarks examples
	MUJOCO_GL=$${MUJOCO_GL:-egl} OMP_NUM_THREADS=$${OMP_NUM_THREADS:-1} $(BIN)/python -m pytest -q \
		-n $(TEST_WORKERS) --dist loadfile $(PYTEST_ARGS)
	$(BIN)/mkdocs build --strict --site-dir .site

test-fast: $(STAMP)
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(BIN)/python -m pytest -q -m "not slow" $(PYTEST_ARGS)

# Every timing benchmark at its default size (minutes), one JSON file each under BENCH_OUT.
bench: $(STAMP)
	mkdir -p $(BENCH_OUT)
	$(BIN)/python benchmarks/bench_world_model.py --json $(BENCH_OUT)/bench_world_model.json
	$(BIN)/python benchmarks/bench_planner.py --json $(BENCH_OUT)/bench_planner.json
	$(BIN)/python benchmarks/bench_actors.py --json $(BENCH_OUT)/bench_actors.json
	$(BIN)/python benchmarks/bench_phases.py --json $(BENCH_OUT)/bench_phases.json
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(BIN)/python benchmarks/bench_collect.py \
		--json $(BENCH_OUT)/bench_collect.json

# On a machine with a GPU: every benchmark on --device cuda plus a short paper-preset pixel run
# (a few minutes), all figures in BENCH_OUT/gpu_check.json (install a CUDA torch: TORCH_SPEC).
gpu-check: $(STAMP)
	mkdir -p $(BENCH_OUT)
	PYTHON=$(BIN)/python benchmarks/gpu_check.sh $(BENCH_OUT)/gpu_check.json

# The sample-efficiency study at its default size (hours on a 2-core CPU; rerunning resumes),
# then the acting ablation on its first MSPP run: runs and table under BENCH_OUT/cartpole-balance.
bench-study: $(STAMP)
	mkdir -p $(BENCH_OUT)
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(BIN)/python benchmarks/sample_efficiency.py \
		--results-dir $(BENCH_OUT)
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(BIN)/python benchmarks/diagnose.py run \
		$(BENCH_OUT)/cartpole-balance/runs/mspp_seed0 --json $(BENCH_OUT)/diagnose.json

clean-venv:
	rm -rf $(VENV)
