# polarfuse — every target installs what it needs (a .venv, and Debian packages when root).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# Debian packages the Python side needs: libusb for Open3D's import.
APT_PY := libusb-1.0-0

.PHONY: run demo test bench lint venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	@sh .ci/system-deps $(APT_PY)
	@$(PYTHON) -c 'import ensurepip' 2>/dev/null || sh .ci/system-deps python3-venv
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test,lint]'
	@touch $@

run: $(STAMP)
	@echo "The GUI is not built yet; running the headless demo on the simulated bench."
	$(PY) -m app.demo

demo: $(STAMP)
	$(PY) -m app.demo

test: $(STAMP)
	@sh .ci/system-deps chromium
	$(MAKE) -C firmware test
	$(PY) -m pytest

bench: $(STAMP)
	$(PY) -m tests.bench.run

lint: $(STAMP)
	$(VENV)/bin/ruff check app drivers fusion sim tests
	$(VENV)/bin/mypy

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
