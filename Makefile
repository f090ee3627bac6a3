# `make run` and `make test` do all the set-up on a fresh machine.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# test processes (pytest-xdist); each test uses one torch thread, so one worker per core
TEST_WORKERS ?= 2

.PHONY: run test install clean

$(PY):
	python3 -m venv $(VENV)

$(STAMP): $(PY) pyproject.toml
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e ".[test]"
	touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(PY) recipes/wcsac.py env=spy_unimodal algo=sac_lag critic=expected alpha=1.0 total_frames=10000 eval_episodes=1000

test: $(STAMP)
	$(PY) -m pytest tests -n $(TEST_WORKERS) --dist worksteal --durations=20

clean:
	rm -rf $(VENV) outputs multirun
