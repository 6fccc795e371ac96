# quakeloop: `make run` (install what running needs + the main HIL job) and `make test` (install what the
# tests need too + every test). Both work from a fresh clone, as root (system packages via apt-get).
SHELL := /bin/bash
VENV  := .venv
PY    := $(VENV)/bin/python
STAMP := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test
# Small matrices everywhere (6x6 plant, 8x8 expm): a multi-threaded BLAS only adds thread hand-off cost to
# each call, which dominates at this size.
export OPENBLAS_NUM_THREADS := 1

.PHONY: install install-test run test test-unit test-vcan lint bench clean

# what running needs: can-utils/iproute2, the venv, the pinned runtime packages
install: $(STAMP)

$(STAMP): pyproject.toml requirements.lock scripts/install_system.sh
	bash scripts/install_system.sh run
	python3 -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q -c requirements.lock -e .
	$(PY) scripts/check_versions.py
	touch $(STAMP)

# what only the tests need on top: Octave (+ QEMU and a kernel where there is no kernel CAN), pytest, ruff
install-test: $(TEST_STAMP)

$(TEST_STAMP): $(STAMP)
	bash scripts/install_system.sh test
	$(VENV)/bin/pip install -q -c requirements.lock -e '.[dev]'
	$(PY) scripts/check_versions.py --dev
	touch $(TEST_STAMP)

run: install
	$(VENV)/bin/quakeloop run --rig configs/rig.toml --record el_centro --pga-gal 100 --rerun save --rt --idle-poll

lint: install-test
	$(VENV)/bin/ruff check core runtime drivers sim_plant fis analysis control tests bench scripts
	$(VENV)/bin/mypy

test-unit: install-test
	$(PY) -m pytest -q -m "not vcan" tests

test-vcan: install-test
	bash scripts/run_vcan_tests.sh

test: install-test lint test-unit test-vcan

bench: install
	$(PY) bench/run_all.py

clean:
	rm -rf $(VENV) runs .pytest_cache .mypy_cache
