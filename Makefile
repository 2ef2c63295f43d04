# Two entry points (README Quick start): `make demo` and `make test`. Each sets itself up first.
SHELL := /bin/bash
VENV := .venv/bin
export OPENBLAS_NUM_THREADS := 1
export MUJOCO_GL ?= egl
export PYTHONWARNINGS := ignore
DEMO_WORK := work/demo
DEMO_SHARDS := shards/demo
DEMO_RUN := runs/demo
DEMO_EPOCHS ?= 30

.PHONY: setup setup-test demo test lint bench clean

setup:
	@scripts/setup.sh dev

setup-test:
	@scripts/setup.sh dev,depth,scale

demo: setup
	$(VENV)/pandora-data build manifests/demo.toml --workdir $(DEMO_WORK) --out $(DEMO_SHARDS)
	$(VENV)/pandora-data validate $(DEMO_SHARDS)
	$(VENV)/pandora-data info $(DEMO_SHARDS)
	$(VENV)/pandora train --dataset $(DEMO_SHARDS) --out $(DEMO_RUN) --epochs $(DEMO_EPOCHS)
	$(VENV)/pandora eval --checkpoint $(DEMO_RUN) --dataset $(DEMO_SHARDS)

test: setup-test
	$(VENV)/python -m pytest -q -p no:cacheprovider tests

lint: setup
	$(VENV)/ruff check .

bench: setup
	for b in benchmarks/bench_*.py; do echo "== $$b"; $(VENV)/python $$b || exit 1; done

clean:
	rm -rf work shards runs
