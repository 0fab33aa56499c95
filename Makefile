# sgrl — every target creates .venv on first use and reinstalls only when pyproject.toml changes.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

TASK   ?= basic
SEEDS  ?= 1
AGENT  ?= ours
PRESET ?= cpu
EXPERT ?= scripted
RUN    ?=
ARGS   ?=

.PHONY: install test test-fast bench exp expert lint clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q -ra $(ARGS)

test-fast: $(STAMP)
	$(PY) -m pytest -q -ra -m "not slow" $(ARGS)

bench: $(STAMP)
	$(PY) -m experiments.bench $(ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) .pytest_cache
