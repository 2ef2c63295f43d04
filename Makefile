# Two entry points (README Quick start): `make demo` and `make test`. Each sets itself up first.
SHELL := /bin/bash
VENV := .venv/bin
export OPENBLAS_NUM_THREADS := 1
export MUJOCO_GL ?= egl
export PYTHONWARNINGS := ignore
DEMO_WORK := work/demo
DEMO_SHARDS := shards/demo
DEMO_RUN := runs/demo
# A CPU-sized schedule (~1760 optimiser steps, about 4 minutes on 2 cores), with `pandora train`'s default
# x0 ("sample") prediction, which learns the residual far faster than epsilon prediction on such
# schedules (README, "What to expect").
DEMO_TRAIN := --epochs 80 --batch-size 32 --down-dims 64,128,256 --lr 1e-3
# Reward fine-tuning of the demo policy, after `make demo` (`make finetune`: the composite reward
# without and with the local oracle, and the HTTP LLM oracle where PANDORA_LLM_BASE_URL is set).
# It is not part of the demo, which must stay under 10 minutes on 2 cores (README, "What to
# expect"); the demo's build runs its two songs side by side (`--jobs 2`).
FINETUNE := --iterations 2 --rollouts-per-iter 2

.PHONY: setup setup-test demo finetune test lint bench clean interop interop-check _interop

setup:
	@scripts/setup.sh dev

setup-test:
	@scripts/setup.sh dev,depth,scale

demo: setup
	$(VENV)/pandora-data build manifests/demo.toml --workdir $(DEMO_WORK) --out $(DEMO_SHARDS) --jobs 2
	$(VENV)/pandora-data validate $(DEMO_SHARDS)
	$(VENV)/pandora-data info $(DEMO_SHARDS)
	@if [ -f $(DEMO_RUN)/train_state.pt ]; then echo "demo: $(DEMO_RUN) already trained (make clean to retrain)"; \
	else $(VENV)/pandora train --dataset $(DEMO_SHARDS) --out $(DEMO_RUN) $(DEMO_TRAIN); fi
	$(VENV)/pandora eval --checkpoint $(DEMO_RUN) --dataset $(DEMO_SHARDS)
	@echo "demo: reward fine-tuning: make finetune (README, \"What to expect\")"
	@echo "demo: the evaluation ($(DEMO_RUN)/eval/eval.md)"; cat $(DEMO_RUN)/eval/eval.md

finetune: setup
	$(VENV)/pandora finetune --checkpoint $(DEMO_RUN) --dataset $(DEMO_SHARDS) --out $(DEMO_RUN)-ft-none --oracle none $(FINETUNE)
	$(VENV)/pandora finetune --checkpoint $(DEMO_RUN) --dataset $(DEMO_SHARDS) --out $(DEMO_RUN)-ft-local --oracle local $(FINETUNE)
	@if [ -n "$$PANDORA_LLM_BASE_URL" ]; then $(VENV)/pandora finetune --checkpoint $(DEMO_RUN) --dataset $(DEMO_SHARDS) --out $(DEMO_RUN)-ft-http --oracle http $(FINETUNE); \
	else echo "demo: set PANDORA_LLM_BASE_URL (+ PANDORA_LLM_MODEL, PANDORA_LLM_API_KEY) to fine-tune with the HTTP LLM oracle too"; fi

test: setup-test
	$(VENV)/python -m pytest -q -p no:cacheprovider tests
	@$(MAKE) --no-print-directory interop-check

# LeRobot 0.4.4 itself loads and iterates the demo shards, in its own venv (LeRobot pins torch < 2.11;
# ~8 GB and ~11 minutes the first time, shared by every clone under ~/.cache/pandora, then a no-op).
# `build` is incremental: with the demo already built it only checks the stages and rewrites nothing.
interop: setup
	@lr="$$(scripts/setup_lerobot.sh | tail -1)" && $(MAKE) --no-print-directory _interop LEROBOT_PY="$$lr/bin/python"

# The step of `make test`: a LeRobot that cannot be installed (no registry) is skipped loudly; shards
# LeRobot cannot load fail the run.
interop-check: setup
	@lr="$$(scripts/setup_lerobot.sh | tail -1)" || { echo "interop: SKIPPED: LeRobot 0.4.4 could not be installed (see above); run make interop when the package registry is reachable"; exit 0; }; \
	$(MAKE) --no-print-directory _interop LEROBOT_PY="$$lr/bin/python"

_interop:
	$(VENV)/pandora-data build manifests/demo.toml --workdir $(DEMO_WORK) --out $(DEMO_SHARDS)
	$(VENV)/pandora-data validate $(DEMO_SHARDS)
	$(LEROBOT_PY) scripts/lerobot_check.py $(DEMO_SHARDS) --repo-id local/demo

lint: setup
	$(VENV)/ruff check .

# Every benchmark with its defaults; the build and view benchmarks on the demo songs (work/bench).
bench: setup
	for b in benchmarks/bench_*.py; do case $$b in */bench_build.py|*/bench_view.py) continue;; esac; \
	  echo "== $$b"; $(VENV)/python $$b || exit 1; done
	@echo "== benchmarks/bench_build.py"
	$(VENV)/python benchmarks/bench_build.py manifests/demo.toml --workdir work/bench --out shards/bench
	@echo "== benchmarks/bench_view.py"
	$(VENV)/python benchmarks/bench_view.py manifests/demo.toml --song nocturne -w work/bench

clean:
	rm -rf work shards runs
