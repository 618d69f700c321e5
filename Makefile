# The two set-up commands of the README: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test bench clean

$(STAMP): setup.py setup.cfg package.xml requirements-ros.txt requirements-dev.txt
	@$(PYTHON) -c 'import sys; v = sys.version_info[:2]; sys.exit(0 if (3, 10) <= v <= (3, 12) else "need Python 3.10-3.12 for the ROS 2 Jazzy wheels, found %d.%d" % v)'
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -r requirements-ros.txt -r requirements-dev.txt
	$(PY) -m pip install -q -e .
	touch $(STAMP)

demo: $(STAMP)
	HOME=$${HOME:-$(CURDIR)} $(VENV)/bin/dual-psd-calib demo

test: $(STAMP)
	HOME=$${HOME:-$(CURDIR)} $(PY) -m pytest -q test

bench: $(STAMP)
	HOME=$${HOME:-$(CURDIR)} $(PY) bench/run.py

clean:
	rm -rf $(VENV) build install log *.egg-info
