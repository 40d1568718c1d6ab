# Two commands: `make demo` and `make test`. Both create .venv if missing and install the project.
# CUDA users: make demo TORCH_SPEC="torch==2.13.0 --index-url https://download.pytorch.org/whl/cu128"
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
STAMP := $(VENV)/.mspp-installed
PYTEST_ARGS ?=

.PHONY: demo test test-fast install lint docs bench clean-venv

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

test: $(STAMP)
	$(BIN)/ruff check mspp_torchrl tests benchmarks examples
	MUJOCO_GL=$${MUJOCO_GL:-egl} OMP_NUM_THREADS=$${OMP_NUM_THREADS:-2} $(BIN)/python -m pytest -q $(PYTEST_ARGS)
	$(BIN)/mkdocs build --strict --site-dir .site

test-fast: $(STAMP)
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(BIN)/python -m pytest -q -m "not slow" $(PYTEST_ARGS)
