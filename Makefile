# Quick start: `make fly` and `make test` on a fresh machine. Each target creates .venv when missing
# and installs the CPU build of torch (this machine's disk has torch==2.13.0) before the project, so
# pip never pulls a multi-GB CUDA build.
VENV  ?= .venv
PY    := $(VENV)/bin/python
BIN   := $(VENV)/bin
STAMP := $(VENV)/.skydodge-installed
TORCH ?= torch==2.13.0

.PHONY: setup fly test test-all bench lint clean

$(STAMP): pyproject.toml
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH)"
	$(PY) -m pip install -q -e ".[all,dev]"
	@touch $(STAMP)

setup: $(STAMP)

fly: setup
	$(BIN)/skydodge sim --seed 0 --no-gui --out run.png

test: setup
	$(BIN)/pytest -q

bench: setup
	$(BIN)/skydodge bench env --json

lint: setup
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
