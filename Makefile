# Set-up and the two everyday commands. Idempotent: the venv is rebuilt only when pyproject.toml
# changes. TORCH_SPEC is overridable (e.g. TORCH_SPEC="torch==2.13.0+cu126" on a GPU box).
PY ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test lint format bench clean

setup: $(STAMP)

LOG := $(VENV)/install.log

$(STAMP): pyproject.toml
	@bash .ci/system-deps
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	@echo "setting up $(VENV) (log: $(LOG))"
	@( $(BIN)/python -m pip install --upgrade pip \
	   && $(BIN)/python -m pip uninstall -y -q opencv-python-headless opencv-python \
	   && $(BIN)/python -m pip install "$(TORCH_SPEC)" \
	   && $(BIN)/python -m pip install -e ".[dev,train,ray]" ) > $(LOG) 2>&1 \
	   || { tail -n 40 $(LOG); echo "set-up failed; see $(LOG)"; exit 1; }
	@touch $(STAMP)

demo: setup
	@bash demo.sh

test: setup
	@$(BIN)/ruff format --check .
	@$(BIN)/ruff check .
	@$(BIN)/python -m mypy
	@$(BIN)/python -m pytest -n 2 -q

lint: setup
	@$(BIN)/ruff format --check .
	@$(BIN)/ruff check .
	@$(BIN)/python -m mypy

format: setup
	@$(BIN)/ruff format .
	@$(BIN)/ruff check --fix .

clean:
	rm -rf $(VENV) build *.egg-info demo_out
