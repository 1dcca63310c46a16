# nmpcgen - set-up, demo, tests and benchmarks.  Everything installs into .venv.
#   make demo      set up, build the default solver and fly it
#   make test      set up and run the test suite
#   make bench     set up and run the benchmarks (results under benchmarks/results/)
# Override the torch pin for another build, e.g. make setup TORCH_SPEC='torch==2.13.0+cu126'.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
PY = $(VENV)/bin/python
PIP = $(PY) -m pip
STAMP = $(VENV)/.nmpcgen-setup

.PHONY: setup demo test bench clean
setup: $(STAMP)

$(STAMP): pyproject.toml Makefile
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip setuptools wheel
	$(PIP) install --quiet "$(TORCH_SPEC)"
	$(PIP) install --quiet -e ".[test]"
	touch $(STAMP)

demo: setup
	$(PY) -m nmpcgen demo

test: setup
	$(PY) -m pytest -q

bench: setup
	$(PY) -m nmpcgen bench qp

clean:
	rm -rf generated build *.egg-info .pytest_cache
