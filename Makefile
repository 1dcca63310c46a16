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

# Tools of the deploy and fault tests: cross-compiler, user-mode qemu, cmake, g++, valgrind.
# Installed with apt-get only when one is missing and apt-get exists (sudo unless root).
DEPLOY_TOOLS = aarch64-linux-gnu-gcc qemu-aarch64 cmake g++ valgrind
DEPLOY_PACKAGES = gcc-aarch64-linux-gnu libc6-dev-arm64-cross qemu-user cmake g++ valgrind

.PHONY: setup deploy-tools demo test bench clean
setup: $(STAMP) deploy-tools

$(STAMP): pyproject.toml Makefile
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip setuptools wheel
	$(PIP) install --quiet "$(TORCH_SPEC)"
	$(PIP) install --quiet -e ".[test,logs]"
	touch $(STAMP)

deploy-tools:
	@missing=""; for t in $(DEPLOY_TOOLS); do command -v $$t >/dev/null 2>&1 || missing="$$missing $$t"; done; \
	if [ -n "$$missing" ]; then \
	  if command -v apt-get >/dev/null 2>&1; then \
	    sudo=""; [ "$$(id -u)" = 0 ] || sudo="sudo"; \
	    echo "setup: missing$$missing; installing $(DEPLOY_PACKAGES)"; \
	    $$sudo apt-get update -qq && \
	    $$sudo env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $(DEPLOY_PACKAGES); \
	  else \
	    echo "setup: warning: missing$$missing and no apt-get; install them for tests/test_deploy.py" >&2; \
	  fi; \
	fi

demo: setup
	$(PY) -m nmpcgen demo

test: setup
	$(PY) -m pytest -q -n 2

bench: setup
	$(PY) -m nmpcgen bench qp

clean:
	rm -rf generated build *.egg-info .pytest_cache
