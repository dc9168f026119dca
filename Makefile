# peghole: `make run` sets up and runs the main job; `make test` sets up and runs the tests.
VENV ?= .venv
PY := $(VENV)/bin/python
PEGHOLE := $(VENV)/bin/peghole

.PHONY: setup run test bench clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml scripts/setup.sh
	bash scripts/setup.sh $(VENV)
	touch $@

run: setup
	$(PEGHOLE) localize

test: setup
	$(PY) -m pytest

bench: setup
	$(PY) benchmarks/perception.py

clean:
	rm -rf $(VENV) build *.egg-info
