# peghole: `make run` sets up and runs the main job; `make test` sets up and runs the tests.
VENV ?= .venv
PY := $(VENV)/bin/python
PEGHOLE := $(VENV)/bin/peghole

.PHONY: setup setup-dev run test test-fast bench clean

setup: $(VENV)/.installed
setup-dev: $(VENV)/.installed-dev

$(VENV)/.installed: pyproject.toml scripts/setup.sh
	bash scripts/setup.sh $(VENV)
	touch $@

$(VENV)/.installed-dev: pyproject.toml scripts/setup.sh
	bash scripts/setup.sh $(VENV) --dev
	touch $@ $(VENV)/.installed

run: setup
	$(PEGHOLE) run

# two workers (pytest-xdist), each test module on one of them (its module fixtures built once)
test: setup-dev
	$(PY) -m pytest -n 2 --dist loadscope --durations=25

# every module's fast tests, without the ones marked slow (under 2 minutes on 2 cores)
test-fast: setup-dev
	$(PY) -m pytest -n 2 --dist loadscope -m "not slow"

bench: setup
	$(PY) benchmarks/perception.py

clean:
	rm -rf $(VENV) build *.egg-info
