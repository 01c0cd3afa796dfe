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
	$(BIN)/skydodge fly --policy ddmp --layouts 3 --seconds 30

test: setup
	$(BIN)/pytest -q -n 2  # two workers, one core each (tests/conftest.py); plain `pytest` runs serially

bench: setup
	$(BIN)/skydodge bench env --json
	$(BIN)/skydodge bench sitl --json

lint: setup
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache

# Retrain every shipped model from scratch (about 10 h on 2 CPU cores): each recipe runs its steps in order
# (resumable: a step whose outputs exist is skipped), ships its files into policies/zoo (the CTBR teacher's:
# policies/zoo/ctbr), exports the graphs and writes the records; zoo-eval measures every record's scores again
# (hours), cards renders every card.
# RECIPE_ARGS passes options on, e.g. make train-vision RECIPE_ARGS=--dry-run (or "--budget tiny", "--from ddm").
RECIPE_ARGS ?=
.PHONY: train-teacher train-teacher-ctbr train-vision zoo-eval cards
train-teacher: setup
	$(BIN)/skydodge train --recipe recipes/teacher.yaml $(RECIPE_ARGS)

train-teacher-ctbr: setup
	$(BIN)/skydodge train --recipe recipes/teacher-ctbr.yaml $(RECIPE_ARGS)

train-vision: setup
	$(BIN)/skydodge train --recipe recipes/vision.yaml $(RECIPE_ARGS)

ZOOS = policies/zoo policies/zoo/ctbr
zoo-eval: setup
	for z in $(ZOOS); do $(PY) -m skydodge.tools.cards $$z --eval || exit 1; done

cards: setup
	for z in $(ZOOS); do $(PY) -m skydodge.tools.cards $$z || exit 1; done
