# Two commands: `make demo` (the main job) and `make test` (the whole suite).
# Both bootstrap .venv when it is missing or requirements.txt / setup.py changed.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
OUT ?= out/demo
SEED ?= 1
PYTEST_ARGS ?=

.PHONY: all demo test results bench clean-shm clean venv

all: test

$(STAMP): requirements.txt setup.py setup.cfg package.xml
	@dpkg -s libusb-1.0-0 >/dev/null 2>&1 || { \
	  echo '[make] installing libusb-1.0-0 (needed by open3d)'; \
	  apt-get update -qq && apt-get install -y -qq libusb-1.0-0 >/dev/null; }
	@test -x $(PY) || { echo '[make] creating $(VENV)'; $(PYTHON) -m venv $(VENV); }
	@echo '[make] installing pinned requirements'
	@$(PY) -m pip install -q --disable-pip-version-check -r requirements.txt
	@$(PY) -m pip install -q --disable-pip-version-check --no-deps -e .
	@touch $(STAMP)

venv: $(STAMP)

clean-shm: $(STAMP)
	@-$(VENV)/bin/fastdds shm clean >/dev/null 2>&1 || true

test: $(STAMP) clean-shm
	$(PY) -m pytest test -q -p no:cacheprovider $(PYTEST_ARGS)
	@-$(VENV)/bin/fastdds shm clean >/dev/null 2>&1 || true

demo: $(STAMP) clean-shm
	$(PY) -m cps_planner.campaign --world worlds/default_campus.yaml --out $(OUT) --seed $(SEED)

results: $(STAMP)
	$(PY) bench/results.py

clean:
	rm -rf build install log out .pytest_cache
