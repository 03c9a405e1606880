# Two commands set up a fresh machine: `make train` and `make test` (see README.md).
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
ARGS   ?=

.PHONY: install train test test-all bench-env bench-learner demo agreement clean-venv

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -e '.[test,export]'
	touch $(STAMP)

install: $(STAMP)

## Runs the default recipe end to end on CPU (train, evaluate, logs under runs/). Extra Hydra overrides: ARGS="..."
train: $(STAMP)
	$(PY) -m tb3nav.recipes.train $(ARGS)

## The test suite without the `slow` marker (what CI runs).
test: $(STAMP)
	WANDB_MODE=offline $(PY) -m pytest -q -m "not slow" $(ARGS)

test-all: $(STAMP)
	WANDB_MODE=offline $(PY) -m pytest -q $(ARGS)

## Env throughput benchmark -> results/bench_env.json
bench-env: $(STAMP)
	$(PY) -m tb3nav.recipes.bench_env $(ARGS)

## Learner speed (updates/s, replayed transitions/s) -> results/bench_learner.json
bench-learner: $(STAMP)
	$(PY) -m tb3nav.recipes.bench_learner $(ARGS)

## Tensor vs PyBullet LIDAR agreement -> results/backend_agreement.json
agreement: $(STAMP)
	$(PY) -m tb3nav.recipes.backend_agreement $(ARGS)

## A random rollout on every stage: one PNG per stage and a GIF under results/demo/
demo: $(STAMP)
	$(PY) -m tb3nav.recipes.demo_env $(ARGS)

clean-venv:
	rm -rf $(VENV)
