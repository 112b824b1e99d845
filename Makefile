# Single entry point. `make demo` sets up and runs the main job, `make test` sets up and runs the tests.
VENV ?= .venv
PY := $(VENV)/bin/python
SCENE ?= mitsuba_scenes/shafts_point.xml

.PHONY: setup demo test test-slow references oracles agreement
setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml scripts/install_llvm.sh
	bash scripts/install_llvm.sh
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $@

demo: setup
	$(VENV)/bin/epi-scatter demo $(SCENE)

test: setup
	$(PY) -m pytest -q

test-slow: setup
	$(PY) -m pytest -q -m slow
