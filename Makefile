# Two commands do everything on a fresh machine (both create the venv if it is missing):
#   make demo   the main job: the demo graph on the default config
#   make test   the whole test suite
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

export AMENT_PREFIX_PATH := $(CURDIR)/$(VENV)
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export PYTHONDONTWRITEBYTECODE := 1

.PHONY: demo test lint bench venv

venv: $(STAMP)

$(STAMP): requirements.txt requirements-dev.txt setup.py
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	# A venv's bundled pip (23.x on CPython 3.11) installs editable via the deprecated
	# setup.py develop, which rejects setup.cfg's ament [develop] section: pin a current one.
	$(PY) -m pip install -q --disable-pip-version-check pip==26.3
	$(PY) -m pip install -q --disable-pip-version-check -r requirements-dev.txt
	$(PY) -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/rs-demo

test: $(STAMP)
	$(PY) -m flake8 rs_estimator msg_adapters test bench setup.py
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) bench/run_all.py
