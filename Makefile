# `make test` builds .venv from the pinned lock file (once) and runs the test suite on the CPU.
PY ?= python3
VENV := .venv
VPY := $(VENV)/bin/python
export HF_HUB_OFFLINE := 1
export TRANSFORMERS_OFFLINE := 1
export TF_CPP_MIN_LOG_LEVEL := 2

.PHONY: venv demo test stats clean

$(VENV)/.installed: requirements.lock pyproject.toml
	$(PY) -m venv $(VENV)
	$(VPY) -m pip install -q --upgrade pip
	$(VPY) -m pip install -q -r requirements.lock
	$(VPY) -m pip install -q --no-deps --no-build-isolation -e .
	touch $@

venv: $(VENV)/.installed

# The main job on the embedded default: generated dataset, tiny model, train, evaluate in MJX, success rate.
demo: venv
	$(VPY) -m train.demo --workdir runs/demo

# Physics (MJX) tests run in their own session with XLA's optimisations on (see tests/conftest.py).
# Each session spreads its test files over TEST_WORKERS processes (pytest-xdist; a file's tests stay
# in one process, for its module fixtures; files marked with one xdist_group share a process, one after
# the other: tests/conftest.py): most tests are bound by one core's XLA compiles, so two workers suit the
# 2-core CI machine (the suite: ~24 min there). TEST_WORKERS=0 runs serially.
SIM_TESTS := $(wildcard tests/test_sim_*.py)
TEST_WORKERS ?= 2
PYTEST := $(VPY) -m pytest --durations=15 -n $(TEST_WORKERS) --dist loadgroup
test: venv
	$(PYTEST) tests $(addprefix --ignore=,$(SIM_TESTS))
	$(if $(SIM_TESTS),SVLA_XLA_OPTIMIZE=1 $(PYTEST) $(SIM_TESTS))

stats: venv
	for c in semanticvla semanticvla_lite openvla_oft; do $(VPY) -m bench.model_stats --config configs/$$c.py; done

clean:
	rm -rf $(VENV) .jax_cache .pytest_cache runs/demo
