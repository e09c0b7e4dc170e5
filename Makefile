# `make demo` and `make test` each build .venv from nothing, then run the main job / the whole suite.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test venv bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# The CPU build of torch lies on the machine's disk; asking for it first keeps pip from a multi-GB CUDA download.
	$(PY) -m pip install --quiet torch==2.13.0 || true
	$(PY) -m pip install --quiet -e '.[test,fast]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/gsrc-mav up --scenario paper --scheme gsrc --seed 0 && $(VENV)/bin/gsrc-mav simulate --scenario paper --scheme all --runs 1000

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(VENV)/bin/gsrc-mav bench sim

clean:
	rm -rf $(VENV) build *.egg-info
