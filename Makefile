# Two commands set everything up on a fresh machine with Python 3.11:
#   make train   - train TD3 on HalfCheetahBulletEnv-v0 (1M steps; see recipes/)
#   make test    - run the test suite
# Each creates .venv on first use: a pinned torch first (so pip never picks a
# build of its own), then `pip install -e .[dev,ray]` (Ray: the tests of
# `td3-rl sweep --backend ray`).
PYTHON ?= python3.11
VENV   ?= .venv
PY     := $(VENV)/bin/python
# torch 2.14.1: torchrl 0.15's compiled extension (segment trees for prioritized
# replay) loads against it; against 2.13.0 it does not. See README "Which torch".
TORCH  ?= torch==2.14.1
STAMP  := $(VENV)/.installed

.PHONY: setup train demo lint test test-quick bench clean

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) (pybullet ships wheels for Python <= 3.11)"; exit 1; }
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check $(TORCH)
	$(PY) -m pip install -q --disable-pip-version-check -e ".[dev,ray]"
	@touch $(STAMP)

setup: $(STAMP)

train: $(STAMP)
	$(PY) recipes/td3_halfcheetah.py $(ARGS)

# A few minutes: learning curve, checkpoint, video and plot in runs/demo (replaced each time).
demo: $(STAMP)
	rm -rf runs/demo
	$(PY) recipes/td3_inverted_pendulum.py --total-steps 6000 --eval-every 2000 --eval-episodes 5 --video --run-dir runs/demo $(ARGS)
	$(VENV)/bin/td3-rl plot runs/demo -o runs/demo/curves.png

# ruff: lint and format check (configured in pyproject.toml); CI runs it before the tests.
lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

# Everything, the tests marked slow included (pyproject's addopts leaves them out of a plain pytest).
test: $(STAMP)
	$(PY) -m pytest -m "" $(ARGS)

# The suite without the tests marked slow (learning runs, fault injection, end-to-end).
test-quick: $(STAMP)
	$(PY) -m pytest $(ARGS)

bench: $(STAMP)
	$(PY) -m pip install -q --disable-pip-version-check -e ".[dev,bench]"
	$(PY) benchmarks/bench_update.py
	$(PY) benchmarks/bench_collect.py
	$(PY) benchmarks/bench_train.py
	$(PY) benchmarks/bench_train.py --buffer-sweep
	@echo "Pairing: td3_rl vs SB3, CleanRL and LeanRL (whole processes; the peers' scripts under peers/ or TD3_RL_PEERS)"
	$(PY) benchmarks/bench_train.py --only td3_rl sb3 cleanrl leanrl

clean:
	rm -rf $(VENV) runs .pytest_cache
