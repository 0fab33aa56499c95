# sgrl — every target creates .venv on first use and reinstalls only when pyproject.toml,
# setup.py, the native kernels' sources or EXTRAS (dev, or dev,gpu for NVIDIA GPUs) change.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
EXTRAS ?= dev
comma  := ,
STAMP  := $(VENV)/.installed-$(subst $(comma),-,$(EXTRAS))

TASK   ?= basic
SEEDS  ?= 1
ENVS_PER_SEED ?= 1
AGENT  ?= ours
PRESET ?= cpu
PROFILE ?= paper
EXPERT ?= scripted
RUN    ?=
ARGS   ?=
EXPERT_FILE := data/experts/$(TASK)-$(PROFILE)-$(EXPERT).npz
RUN_DIR := $(if $(RUN),$(RUN),runs/$(TASK)-$(AGENT)-$(PRESET)-s$(SEEDS))
# Every command runs under mimalloc (sgrl/allocator.py says why; SGRL_ALLOCATOR=system opts out).
RUNPY  = env $$($(PY) -m sgrl.allocator) $(PY)

.PHONY: install test test-fast bench exp expert paper report study study-report final-report lint clean

# `pip install` builds sgrl's native kernels too (setup.py: oneDNN's convolutions, the
# pools, the top-k); where they cannot be built (no g++, not Linux x86-64) the install
# still succeeds and sgrl runs on XLA. The line it prints after installing says which.
install: $(STAMP)

$(STAMP): pyproject.toml setup.py $(wildcard sgrl/kernels/_native/*.cc sgrl/kernels/_native/*.h)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[$(EXTRAS)]'
	$(PY) -m sgrl.kernels
	touch $(STAMP)

# The suite runs on TEST_WORKERS pytest-xdist workers, a file to a worker (a module's
# fixtures, such as test_train's reference run, are built once); TEST_WORKERS=0 runs it
# in this process.
TEST_WORKERS ?= 2
PYTEST = $(RUNPY) -m pytest -q -ra -n $(TEST_WORKERS) --dist loadfile

test: $(STAMP)
	$(PYTEST) $(ARGS)

test-fast: $(STAMP)
	$(PYTEST) -m "not slow" $(ARGS)

bench: $(STAMP)
	$(RUNPY) -m experiments.bench $(ARGS)

# Train AGENT on TASK for SEEDS seeds with PRESET; the same command resumes RUN. The
# configuration is checked first, so a bad value is refused before the expert data (which
# every agent but dqn reads) is collected.
EXP_ARGS = $(PRESET) --task $(TASK) --profile $(PROFILE) --agent $(AGENT) --seeds $(SEEDS) \
	  --envs-per-seed $(ENVS_PER_SEED) --expert $(EXPERT_FILE) --run-dir $(RUN_DIR) $(ARGS)
exp: $(STAMP)
	@$(RUNPY) -m experiments.exp $(EXP_ARGS) --check
	@$(if $(filter dqn,$(AGENT)),true,test -f $(EXPERT_FILE) || $(RUNPY) -m sgrl.experts \
	  --task $(TASK) --profile $(PROFILE) --expert $(EXPERT) --out $(EXPERT_FILE))
	$(RUNPY) -m experiments.exp $(EXP_ARGS)

# Collect the expert dataset of TASK (10,000 state pairs of a 0.05-greedy expert).
expert: $(STAMP)
	$(RUNPY) -m sgrl.experts --task $(TASK) --profile $(PROFILE) --expert $(EXPERT) --out $(EXPERT_FILE) $(ARGS)

# The paper's comparison (agents x TASK, or TASK=all), resumable; then its tables and plots.
paper: $(STAMP)
	$(RUNPY) -m experiments.paper --tasks $(TASK) --seeds $(SEEDS) --envs-per-seed $(ENVS_PER_SEED) \
	  --preset $(PRESET) $(ARGS)

# The diagnostic study (experiments/study.py): STAGE=screen, dev, confirm or final, resumable; then
# results/study.md. `make study-report` rebuilds the report from results/study/ alone.
STAGE ?= screen
study: $(STAMP)
	$(RUNPY) -m experiments.study run --stage $(STAGE) $(ARGS)

study-report: $(STAMP)
	$(PY) -m experiments.study report $(ARGS)

# The method's pre-registered final test (experiments/final.py): results/final.json and
# final.md from the committed units of seeds 100-109 alone.
final-report: $(STAMP)
	$(PY) -m experiments.final $(ARGS)

report: $(STAMP)
	$(RUNPY) -m experiments.report $(ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) .pytest_cache build sgrl/kernels/_native/*.so
