# Set-up is two commands: `make demo` and `make test`. Both create the venv on first use.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
RUNS ?= runs

.PHONY: venv demo test bench clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	# torch first, pinned to the CPU wheel on disk (a looser spec pulls a multi-GB CUDA build)
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev,plot]'
	touch $(STAMP)

demo: venv
	$(BIN)/dnpg run scenarios/path-3-2-1.toml --out $(RUNS)/demo-3-2-1 --set train.rounds=100

test: venv
	$(BIN)/lint-imports  # the layers and contracts of pyproject.toml [tool.importlinter]
	$(BIN)/python -m pytest -q -m 'not slow' tests

bench: venv
	$(BIN)/python bench/learning.py

clean:
	rm -rf $(VENV) $(RUNS) .pytest_cache
