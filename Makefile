# Two commands set up a fresh machine: `make train` and `make test` (see README.md).
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
ARGS   ?=

.PHONY: install train test test-all report study study-quick chaos error-cases rerun-agreement bench-env bench-learner profile-dreamer demo agreement clean-venv

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -e '.[test,export,sweep]' -c constraints.txt
	touch $(STAMP)

install: $(STAMP)

## Runs the default recipe end to end on CPU (train, evaluate, logs under runs/). Extra Hydra overrides: ARGS="..."
train: $(STAMP)
	$(PY) -m tb3nav.recipes.train $(ARGS)

## The test suite without the `slow` marker (what CI runs), one pytest worker per core (each test uses one thread;
## a file's tests stay on one worker, so its module fixtures are built once).
test: $(STAMP)
	WANDB_MODE=offline $(PY) -m pytest -q -m "not slow" -n auto --dist loadfile $(ARGS)

test-all: $(STAMP)
	WANDB_MODE=offline $(PY) -m pytest -q $(ARGS)

## The study's tables and curves (results/study/), docs/results.md, docs/benchmarks.md and the README's results
## region, from the folders under results/
report: $(STAMP)
	$(PY) -m tb3nav.recipes.report $(ARGS)

## The whole study from scratch (grid and budgets: conf/study_grid/full.yaml): every run through the joblib launcher,
## 2 jobs of 1 thread, stages 4 -> 5 -> 6 as a curriculum; then the finished runs exported into results/ and the report
study: $(STAMP)
	$(PY) -m tb3nav.recipes.study $(ARGS)

## The same path on a debug grid (conf/study_grid/quick.yaml) in minutes, all under runs/study-quick/
study-quick: $(STAMP)
	$(PY) -m tb3nav.recipes.study study_grid=quick $(ARGS)

## Env throughput benchmark -> results/bench_env.json (ARGS="--baseline REV": against another commit)
bench-env: $(STAMP)
	$(PY) -m benchmarks.bench_env $(ARGS)

## Learner speed (updates/s, replayed transitions/s, the matrix-product limit, vs Stable-Baselines3)
## -> results/bench_learner.json (ARGS="--quick": 2 s per record)
bench-learner: $(STAMP)
	$(PY) -m pip install -q -e '.[bench]' -c constraints.txt
	$(PY) -m benchmarks.bench_learner $(ARGS)

## End-to-end training speed of config variants, back to back (default: dreamerv3_small stage 1 at 360 beams,
## eager against compile_losses) -> results/bench_train.json
bench-train: $(STAMP)
	$(PY) -m benchmarks.bench_train $(ARGS)

## Where a DreamerV3 update's time goes, at 1 and 2 threads: the loss pieces, backward, optimiser and top ops
## (ARGS="--compiled-networks": also what compiling its networks buys) -> results/profile_dreamer.json
profile-dreamer: $(STAMP)
	$(PY) -m benchmarks.profile_dreamer $(ARGS)

## Tensor vs PyBullet LIDAR agreement -> results/backend_agreement.json
agreement: $(STAMP)
	$(PY) -m benchmarks.backend_agreement $(ARGS)

## A random rollout on every stage: one PNG per stage and a GIF under results/demo/
demo: $(STAMP)
	$(PY) -m benchmarks.demo_env $(ARGS)

clean-venv:
	rm -rf $(VENV)

## Exact resume under SIGKILL: TD3 and DreamerV3 debug runs killed at 20 random moments each, every algorithm on the
## tensor and the kinematic PyBullet backend and TD3 on dynamic PyBullet 5 times each -> results/chaos.json
chaos: $(STAMP)
	$(PY) -m benchmarks.chaos $(ARGS)

## Each results folder against its earlier committed versions by other code, same config and budget (git history):
## per-episode eval.csv byte for byte -> results/rerun_agreement.json
rerun-agreement: $(STAMP)
	$(PY) -m benchmarks.rerun_agreement $(ARGS)

## Every user error of issue 17 as a real command line: exit status, stderr, files written -> results/error_cases.json
error-cases: $(STAMP)
	$(PY) -m benchmarks.error_cases $(ARGS)
