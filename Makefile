# The two set-up commands of the README: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test bench clean browser urdf-tools

$(STAMP): setup.py setup.cfg package.xml requirements-ros.txt requirements-dev.txt
	@$(PYTHON) -c 'import sys; v = sys.version_info[:2]; sys.exit(0 if (3, 10) <= v <= (3, 12) else "need Python 3.10-3.12 for the ROS 2 Jazzy wheels, found %d.%d" % v)'
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -r requirements-ros.txt -r requirements-dev.txt
	$(PY) -m pip install -q -e .
	touch $(STAMP)

demo: $(STAMP)
	HOME=$${HOME:-$(CURDIR)} $(VENV)/bin/dual-psd-calib demo

# ruff first (ruff.toml), over the whole tree.
test: $(STAMP) browser urdf-tools
	$(VENV)/bin/ruff check .
	HOME=$${HOME:-$(CURDIR)} $(PY) -m pytest -q test

# Debian's chromium, for the test that opens the HTML report in a real headless browser. Without root
# or apt it is not installed and that one test is skipped (it says so).
browser:
	@command -v chromium >/dev/null 2>&1 || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 && \
	  { DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null 2>&1 || \
	    { apt-get update -q >/dev/null 2>&1 && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null 2>&1; }; }; } || \
	  echo "chromium not installed: the report's browser test will be skipped"

# Debian's check_urdf (liburdfdom-tools), for the test that reads our URDF with the C++ parser; skipped without.
urdf-tools:
	@command -v check_urdf >/dev/null 2>&1 || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 && \
	  { DEBIAN_FRONTEND=noninteractive apt-get install -y -q liburdfdom-tools >/dev/null 2>&1 || \
	    { apt-get update -q >/dev/null 2>&1 && DEBIAN_FRONTEND=noninteractive apt-get install -y -q liburdfdom-tools >/dev/null 2>&1; }; }; } || \
	  echo "liburdfdom-tools not installed: the check_urdf test will be skipped"

bench: $(STAMP)
	HOME=$${HOME:-$(CURDIR)} $(PY) bench/run.py

clean:
	rm -rf $(VENV) build install log *.egg-info
