# Two commands do all the set-up on a fresh machine:
#   make demo   - creates .venv on first use, installs, runs run_demo.py on the built-in default
#   make test   - the same set-up, then the test suite
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
PYTHON ?= python3
ARGS   ?=

.PHONY: demo test setup sysdeps lint clean

demo: $(STAMP)
	$(PY) run_demo.py $(ARGS)

test: $(STAMP)
	$(VENV)/bin/lint-imports --no-cache
	OMP_NUM_THREADS=2 $(PY) -m pytest -q $(ARGS)

setup: $(STAMP)

# open3d needs libusb-1.0 to import; install it when missing (root on our machines).
sysdeps:
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
		echo "installing libusb-1.0-0 (needed by open3d)"; \
		(apt-get update -qq && apt-get install -y -qq libusb-1.0-0) || \
		{ echo "error: please install the Debian package libusb-1.0-0 (open3d needs it)"; exit 1; }; \
	fi

# constraints.txt pins the tested versions (simulated datasets depend on them); where they cannot
# be installed, the newest matching ones are taken, with a warning.
PINNED := $(PY) -m pip install -q -c constraints.txt -e '.[dev]'
$(STAMP): pyproject.toml constraints.txt | sysdeps
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	@echo "$(PINNED)"
	@$(PINNED) || { \
		echo "warning: the versions pinned in constraints.txt do not install here; taking the newest matching ones"; \
		echo "warning: simulated datasets (and the benchmark's figures) may then differ from docs/benchmark"; \
		$(PY) -m pip install -q -e '.[dev]'; }
	touch $(STAMP)

lint: $(STAMP)
	$(PY) -m ruff check app reconstruction grasping tests run_demo.py

clean:
	rm -rf $(VENV) runs .pytest_cache
