# The two commands a user runs: `make demo` and `make test`. Each sets itself up.
VENV := .venv
PY := $(VENV)/bin/python
export EGL_PLATFORM ?= surfaceless

.PHONY: setup demo test kernel-test lint bench clean

$(VENV)/.pinfactory-ready: pyproject.toml scripts/setup.sh
	./scripts/setup.sh

setup: $(VENV)/.pinfactory-ready

demo: setup
	$(VENV)/bin/pinfactory demo

test: setup
	$(VENV)/bin/ruff check .
	$(PY) -m pytest

# the device's kernel-facing code against real drivers in a QEMU guest (also part of `test`)
kernel-test: setup
	$(PY) -m pytest tests/kernel

lint: setup
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache
