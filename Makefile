# fedrsu developer entry points. `make smoke` and `make test` work on a fresh machine with Python 3.11.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
TORCH_VERSION := 2.13.0
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
STAMP = $(VENV)/.fedrsu-installed-$(TORCH_BUILD)
# which torch build: auto (CUDA when `nvidia-smi -L` lists a GPU, else CPU), or force cpu / cuda
TORCH ?= auto
# test workers (pytest-xdist): the suite's Ray and subprocess tests wait on process start-ups more than they
# compute, so two workers on two cores finish in about 2/3 of the time; TEST_WORKERS=0 runs it in this process
TEST_WORKERS ?= 2
TORCH_BUILD := $(if $(filter auto,$(TORCH)),$(shell nvidia-smi -L 2>/dev/null | grep -q GPU && echo cuda || echo cpu),$(TORCH))
CPU_INDEX := https://download.pytorch.org/whl/cpu

.PHONY: setup smoke test test-slow test-all bench clean

setup: $(STAMP)

# open3d needs libusb at import time. torch is installed *before* the project, in the build
# chosen above, so that no dependency can pull another one: PyPI's Linux x86_64 torch is the
# CUDA build; the CPU build (+cpu) comes from a local wheel when pip finds one, else from
# PyTorch's CPU index (aarch64 wheels on PyPI are CPU builds already).
$(STAMP): pyproject.toml
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
		echo "installing libusb-1.0-0 (open3d needs it)"; \
		$(SUDO) apt-get install -y -q libusb-1.0-0 || { $(SUDO) apt-get update -q && $(SUDO) apt-get install -y -q libusb-1.0-0; }; \
	fi
	$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "fedrsu needs Python >= 3.11"'
	$(PYTHON) -m venv $(VENV)
	@case "$(TORCH_BUILD)" in cpu|cuda) ;; *) echo "error: TORCH must be auto, cpu or cuda, got '$(TORCH)'" >&2; exit 2;; esac
	@echo "installing torch $(TORCH_VERSION), $(TORCH_BUILD) build (TORCH=$(TORCH); force one with make setup TORCH=cpu|cuda)"
	@if [ "$(TORCH_BUILD)" = cuda ] || [ "$$(uname -m)" != x86_64 ]; then \
		$(BIN)/pip install -q torch==$(TORCH_VERSION); \
	else \
		$(BIN)/pip install -q "torch==$(TORCH_VERSION)+cpu" 2>/dev/null \
		|| $(BIN)/pip install -q "torch==$(TORCH_VERSION)+cpu" --extra-index-url $(CPU_INDEX); \
	fi
	@echo "$(TORCH_BUILD)" > $(VENV)/.torch-build
	$(BIN)/pip install -q -e ".[test]"
	@touch $@

smoke: setup
	$(BIN)/python -m fedrsu.sweep --grid sweeps/smoke.yaml

# the test suite: everything not marked `slow` (under 5 minutes on 2 cores)
test: setup
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadgroup -m "not slow"

# the tests marked `slow` (Tune sweeps, `ray start` clusters, `ray job submit`, killed processes): CI runs them after `make test`
test-slow: setup
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadgroup -m slow

# both in one pytest session
test-all: setup
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadgroup

bench: setup
	@for b in bench/*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) ray_results mlartifacts mlflow.db .pytest_cache
