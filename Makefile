# The two entry points: `make demo` (the main job) and `make test` (every Rust and Python test).
# Each creates .venv if missing, installs the pinned requirements, builds the extension with
# `maturin develop`, and is safe to rerun.

PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
DEPS := $(VENV)/.deps-installed

.PHONY: demo test test-rust test-python bench develop venv clean data policies

$(PY):
	$(PYTHON) -m venv $(VENV)

$(DEPS): requirements-dev.txt requirements-assets.txt | $(PY)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements-dev.txt
	$(PY) -m pip install --quiet --no-deps -r requirements-assets.txt
	touch $(DEPS)

venv: $(DEPS)

develop: $(DEPS)
	. $(VENV)/bin/activate && maturin develop --release --quiet

demo: develop
	$(VENV)/bin/faster demo

test-rust:
	cargo test --locked -p faster-core

test-python: develop
	$(PY) -m pytest

test: test-rust test-python

bench: develop
	cargo bench --locked -p faster-core
	$(PY) benches/bench_bookkeeping.py
	$(PY) benches/bench_ttfa.py

# The demonstrations and the shipped policies (python/faster/checkpoints), exactly as committed.
# About 15 minutes of collection and 6 x ~15 minutes of training on a 2-core CPU.
FASTER := $(VENV)/bin/faster
CKPT := python/faster/checkpoints
TRAIN := --preset default --steps 3000 --batch-size 32 --horizon 24 --save-dtype float16 --seed 0 --no-progress

data: develop
	$(FASTER) collect --task reaction --episodes 160 --seed 0 --out data/reaction
	$(FASTER) collect --task pick --episodes 100 --seed 0 --out data/pick
	$(FASTER) collect --task reaction --episodes 20 --seed 50000 --out data/reaction-heldout
	$(FASTER) collect --task pick --episodes 20 --seed 50000 --out data/pick-heldout

policies: data
	for task in reaction pick; do \
	  $(FASTER) train --data data/$$task --out $(CKPT)/$$task/faster $(TRAIN) --mix-p 0.5 --max-delay 10; \
	  $(FASTER) train --data data/$$task --out $(CKPT)/$$task/rtc-train $(TRAIN) --mix-p 0 --max-delay 10; \
	  $(FASTER) train --data data/$$task --out $(CKPT)/$$task/plain $(TRAIN) --mix-p 0 --max-delay 0; \
	done

clean:
	rm -rf $(VENV) target
