# polarfuse — every target installs what it needs (a .venv, and Debian packages when root).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# Debian packages the Python side needs: libusb for Open3D's import.
APT_PY := libusb-1.0-0
# The Qt xcb platform's libraries, and Xvfb for the GL views' tests and benches.
APT_GUI := libxcb-icccm4 libxcb-keysyms1 xvfb xauth
# One pytest worker a core; tests/conftest.py puts each module, and the wall-clock tests
# together, on one worker (xdist_group). PYTEST_XDIST= runs the suite in one process.
PYTEST_XDIST ?= -n auto --dist loadgroup

.PHONY: run demo test test-fast bench lint venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	@sh .ci/system-deps $(APT_PY)
	@$(PYTHON) -c 'import ensurepip' 2>/dev/null || sh .ci/system-deps python3-venv
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test,lint]'
	$(PY) -m app.warmup  # numba compiles once here, not in a live receiver or the first capture
	@touch $@

run: $(STAMP)
	@sh .ci/system-deps $(APT_GUI)
	@if [ -n "$$DISPLAY$$WAYLAND_DISPLAY" ]; then $(PY) -m app.cli gui; else \
		echo "No display (DISPLAY and WAYLAND_DISPLAY are unset): running make demo instead."; \
		$(MAKE) --no-print-directory demo; fi

demo: $(STAMP)
	$(PY) -m app.demo

# The wall-clock tests (marker realtime, tests/conftest.py) run alone, after the rest; both
# parts always run, and either failing fails the target.
test: $(STAMP)
	@sh .ci/system-deps $(APT_GUI)
	@sh .ci/system-deps tshark  # the Wireshark dissector's tests (drivers/wireshark/)
	@sh .ci/system-deps chromium
	$(MAKE) -C firmware test
	@rc=0; $(PY) -m pytest -m "not realtime" $(PYTEST_XDIST) || rc=$$?; \
		$(PY) -m pytest -m realtime -p no:xdist || rc=$$?; exit $$rc

# The edit loop: every test not marked slow (each over ~3 s), in well under a minute.
test-fast: $(STAMP)
	@sh .ci/system-deps $(APT_GUI)
	$(PY) -m pytest -m "not slow" $(PYTEST_XDIST)

bench: $(STAMP)
	@sh .ci/system-deps $(APT_GUI)
	$(PY) -m tests.bench.run

lint: $(STAMP)
	$(VENV)/bin/ruff check app drivers fusion sim tests
	$(VENV)/bin/mypy

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
