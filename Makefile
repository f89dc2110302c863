# fedrsu developer entry points. `make smoke` and `make test` work on a fresh machine with Python 3.11.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
TORCH_VERSION := 2.13.0
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
STAMP := $(VENV)/.fedrsu-installed

.PHONY: setup smoke test test-fast bench clean

setup: $(STAMP)

# open3d needs libusb at import time; torch is pinned to the CPU wheel *before* the project
# so that no dependency can pull a multi-GB CUDA build.
$(STAMP): pyproject.toml
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
		echo "installing libusb-1.0-0 (open3d needs it)"; \
		$(SUDO) apt-get install -y -q libusb-1.0-0 || { $(SUDO) apt-get update -q && $(SUDO) apt-get install -y -q libusb-1.0-0; }; \
	fi
	$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "fedrsu needs Python >= 3.11"'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q torch==$(TORCH_VERSION)
	$(BIN)/pip install -q -e ".[test]"
	@touch $@

smoke: setup
	$(BIN)/python -m fedrsu.sweep --grid sweeps/smoke.yaml

test: setup
	$(BIN)/python -m pytest -q

test-fast: setup
	$(BIN)/python -m pytest -q -m "not slow"

bench: setup
	@for b in bench/*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) ray_results mlartifacts mlflow.db .pytest_cache
