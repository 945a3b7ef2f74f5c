# Every target does its own set-up on a fresh machine: a virtual environment in .venv with the
# project and its test extras installed.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.cliport-installed
# Two pytest-xdist workers (one torch thread each) on the 2-core machines this runs on. worksteal:
# a worker that runs out of tests takes queued ones from the other (with the default 'load',
# one worker sat idle for the last 18 minutes while the other ran the full-size preset tests).
PYTEST_ARGS ?= -n 2 --dist worksteal --durations=25

.PHONY: install test test-ray test-fast quickstart clean

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.14.1 torchvision==0.29.1
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

# The linter, then the full suite, slow tests included (this is what CI runs). The Ray tests start
# Ray's daemons and kill real workers: they run after the rest, one at a time, in a session and PID
# namespace of their own (tests/isolated.sh), so nothing outside them can be signalled.
test: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m pytest -q -m "not ray" $(PYTEST_ARGS)
	$(MAKE) test-ray

RAY_PYTEST := tests/isolated.sh $(PY) -m pytest -q -p no:xdist

test-ray: $(STAMP)
	$(RAY_PYTEST) -m ray --durations=10

# Everything but the tests marked slow.
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow and not ray" $(PYTEST_ARGS)
	$(RAY_PYTEST) -m "ray and not slow"

# Demos -> train cliport and transporter briefly -> evaluate -> print the table (CPU, random-init encoders).
quickstart: $(STAMP)
	$(PY) -m cliport quickstart

clean:
	rm -rf $(VENV) build *.egg-info
