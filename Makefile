# The two commands a newcomer needs: `make quickstart` (the main job) and `make test`.
# Both create ./.venv (from the python3 on PATH) on first use and install the pinned package there, so they also work
# where the system python3 refuses pip installs (PEP 668: Debian 12, Ubuntu 24.04). PY=/path/to/python uses that
# interpreter (and its environment) instead.
VENV ?= .venv
PY ?= $(VENV)/bin/python
EXTRAS ?= sim,flow,serve
TEST_EXTRAS ?= sim,flow,serve,qwen,text,lerobot,dev
# System packages (Debian/Ubuntu) for the venv and for offscreen MuJoCo rendering through EGL + Mesa on the CPU:
# libegl1 pulls libegl-mesa0/libglvnd0; PyOpenGL also needs a GL library (libopengl0). Checked by hiding the libraries.
APT_PACKAGES := make python3-venv libegl1 libgl1-mesa-dri libopengl0
export MUJOCO_GL ?= egl
export OMP_NUM_THREADS ?= 2

.PHONY: venv system-deps install install-test quickstart test test-fast lint env-metaworld

venv:
	@if [ "$(PY)" = "$(VENV)/bin/python" ] && [ ! -x "$(PY)" ]; then python3 -m venv $(VENV); fi

system-deps:  # as root: apt-get install the system packages above
	apt-get update -qq || true
	DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $(APT_PACKAGES)

install: venv
	$(PY) -m pip install -q -c constraints.txt -e ".[$(EXTRAS)]"

quickstart: install
	$(PY) -m himem.cli.main quickstart --out runs/quickstart

# openpi's stock client (the wire-compatibility test drives `himem serve` with it) declares numpy<2 but runs on numpy 2:
# it goes in without its declared dependencies, beside the one it uses (dm-tree).
install-test: venv
	$(PY) -m pip install -q -c constraints.txt -e ".[$(TEST_EXTRAS)]" dm-tree
	$(PY) -m pip install -q -c constraints.txt --no-deps openpi-client

test: install-test env-metaworld  # the Meta-World venv: the served-policy client test runs in it
	$(PY) -m pytest -q

test-fast:
	$(PY) -m pytest -q -m "not slow and not dist"

lint:
	$(PY) -m ruff check src tests benchmarks

# Meta-World in its own venv (its simulator pins: metaworld 3.1.1, mujoco 3.3.0), with himem's torch-free client
# (--no-deps: no torch, no main-environment mujoco). `himem bench metaworld` drives it.
env-metaworld:
	@[ -x .venv-metaworld/bin/python ] || python3 -m venv .venv-metaworld
	.venv-metaworld/bin/python -m pip install -q -r envs/metaworld/requirements.txt
	.venv-metaworld/bin/python -m pip install -q --no-deps -e .
