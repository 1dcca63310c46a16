# nmpcgen - set-up, demo, tests and benchmarks.  Everything installs into .venv.
#   make demo      set up, build the default solver and fly it
#   make test      set up, lint and run the suite (every test not marked slow)
#   make test-all  the whole suite, the tests marked slow too
#   make bench     set up and run the benchmarks (results under benchmarks/results/)
#   make lint      ruff check and ruff format --check (part of make test)
#   make docs      the documentation, warnings as errors (part of make test; site in build/site)
#   make aarch64-libtorch   fetch the aarch64 torch wheel's libtorch for the cross-built runner test
# Override the torch pin for another build, e.g. make setup TORCH_SPEC='torch==2.13.0+cu126'.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
PY = $(VENV)/bin/python
PIP = $(PY) -m pip
STAMP = $(VENV)/.nmpcgen-setup

# Tools of the deploy and fault tests: cross-compilers (C, and C++ for the libtorch runner), user-mode
# qemu, cmake, g++, valgrind.  Installed with apt-get only when one is missing and apt-get exists
# (sudo unless root).
DEPLOY_TOOLS = aarch64-linux-gnu-gcc aarch64-linux-gnu-g++ qemu-aarch64 cmake g++ valgrind
DEPLOY_PACKAGES = gcc-aarch64-linux-gnu g++-aarch64-linux-gnu libc6-dev-arm64-cross qemu-user cmake g++ valgrind

# The aarch64 libtorch of the cross-built runner test (tests/test_aarch64_runner.py): the headers and
# CPU libraries of PyPI's aarch64 torch wheel (the version of TORCH_SPEC), and the two CUDA runtime
# libraries its libtorch_cpu.so links against (the versions that wheel's cuda-toolkit pin names).
# Unpacked once per machine into a cache folder shared by every checkout (about 700 MB).
AARCH64_TORCH_VERSION ?= 2.13.0
AARCH64_CUDA_WHEELS ?= nvidia-cuda-runtime==13.0.96 nvidia-cuda-cupti==13.0.85
AARCH64_LIBTORCH ?= $(HOME)/.cache/nmpcgen/aarch64-libtorch-$(AARCH64_TORCH_VERSION)
AARCH64_PLATFORMS = --platform manylinux_2_28_aarch64 --platform manylinux_2_25_aarch64 --platform manylinux_2_17_aarch64

.PHONY: setup deploy-tools demo test test-all bench lint docs aarch64-libtorch clean
setup: $(STAMP) deploy-tools

$(STAMP): pyproject.toml Makefile
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip setuptools wheel
	$(PIP) install --quiet "$(TORCH_SPEC)"
	$(PIP) install --quiet -e ".[experiments,test,logs,docs,lint]"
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

test: setup lint
	$(PY) -m pytest -q -n 2 -m "not slow" --durations=30

test-all: setup lint
	$(PY) -m pytest -q -n 2 --durations=30

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

docs: setup
	$(VENV)/bin/mkdocs build --strict --quiet

aarch64-libtorch: $(AARCH64_LIBTORCH)/.complete
	@echo $(AARCH64_LIBTORCH)

$(AARCH64_LIBTORCH)/.complete:
	@mkdir -p $(dir $(AARCH64_LIBTORCH))
	@flock $(AARCH64_LIBTORCH).lock sh -ec ' \
	  dest="$(AARCH64_LIBTORCH)"; [ -f "$$dest/.complete" ] && exit 0; \
	  tmp=$$(mktemp -d "$$dest.tmp.XXXXXX"); trap "rm -rf $$tmp" EXIT; \
	  python3 -m pip download --quiet --no-deps --only-binary=:all: $(AARCH64_PLATFORMS) \
	    --python-version 3.12 --implementation cp -d "$$tmp/wheels" \
	    "torch==$(AARCH64_TORCH_VERSION)" $(AARCH64_CUDA_WHEELS) \
	    || { echo "aarch64-libtorch: pip download failed (no access to the package registry?)" >&2; exit 3; }; \
	  mkdir "$$tmp/out"; \
	  unzip -q "$$tmp"/wheels/torch-*.whl -d "$$tmp/out" "torch/include/*" "torch/lib/libc10.so" \
	    "torch/lib/libtorch_cpu.so" "torch/lib/libgomp.so*" "torch/lib/libgfortran.so*" \
	    "torch/lib/libnvpl*" "torch/lib/libarm_compute*" "torch/version.py"; \
	  for w in "$$tmp"/wheels/nvidia_*.whl; do unzip -q -o "$$w" -d "$$tmp/out" "nvidia/*/lib/*.so*"; done; \
	  rm -rf "$$dest"; mv "$$tmp/out" "$$dest"; touch "$$dest/.complete"'

bench: setup
	$(PY) -m nmpcgen bench qp --out benchmarks/results

clean:
	rm -rf generated build *.egg-info .pytest_cache
