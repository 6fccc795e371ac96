# quakeloop: `make run` (install + the main HIL job) and `make test` (install + every test).
SHELL := /bin/bash
VENV  := .venv
PY    := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# Small matrices everywhere (6x6 plant, 8x8 expm): a multi-threaded BLAS only adds hand-off cost on a
# 2-core machine (measured 5.3 ms vs 0.018 ms for one 8x8 expm under load).
export OPENBLAS_NUM_THREADS := 1

.PHONY: install run test test-unit test-vcan lint bench clean

install: $(STAMP)

$(STAMP): pyproject.toml requirements.lock scripts/install_system.sh
	bash scripts/install_system.sh
	python3 -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q -c requirements.lock -e '.[dev]'
	$(PY) scripts/check_versions.py
	touch $(STAMP)

run: install
	$(VENV)/bin/quakeloop run --rig configs/rig.toml --record el_centro --pga-gal 100 --rerun save --rt --idle-poll

lint: install
	$(VENV)/bin/ruff check core runtime drivers sim_plant fis analysis control tests bench scripts

test-unit: install
	$(PY) -m pytest -q -m "not vcan" tests

test-vcan: install
	bash scripts/run_vcan_tests.sh

test: install lint test-unit test-vcan

bench: install
	$(PY) bench/run_all.py

clean:
	rm -rf $(VENV) runs .pytest_cache
