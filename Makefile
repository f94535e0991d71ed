# Set-up and the project's checks. `make demo` and `make test` work on a fresh clone.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test lint clean gpu-bundle offline-check

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

demo: setup
	$(BIN)/parallelnet demo

test: setup
	$(BIN)/python -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder --durations=30

lint: setup
	$(BIN)/ruff check .

gpu-bundle:  # .whl/ for an offline GPU node's own image (air-gapped clusters); prints its one command (docs/offline-gpu-node.md)
	bash launch/gpu_bundle.sh

offline-check:  # that image replicated here (.venv-offline): the bundle, imports, world --check, CPU tests, gpu_check --dry-run
	bash launch/offline_replica.sh

clean:
	rm -rf $(VENV) build *.egg-info
