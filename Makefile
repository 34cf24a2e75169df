# The two commands a newcomer needs: `make quickstart` (the main job) and `make test`.
PY ?= python3
EXTRAS ?= sim,flow,serve
TEST_EXTRAS ?= sim,flow,serve,qwen,text,dev
export MUJOCO_GL ?= egl
export OMP_NUM_THREADS ?= 2

.PHONY: install install-test quickstart test test-fast lint

install:
	$(PY) -m pip install -q -c constraints.txt -e ".[$(EXTRAS)]"

quickstart: install
	himem quickstart --out runs/quickstart

install-test:
	$(PY) -m pip install -q -c constraints.txt -e ".[$(TEST_EXTRAS)]"

test: install-test
	$(PY) -m pytest -q

test-fast:
	$(PY) -m pytest -q -m "not slow and not dist"

lint:
	$(PY) -m ruff check src tests benchmarks
