# hotfloc_ros: `make demo` runs the main job, `make test` runs the test suite.
# Both set up everything on first use (apt packages, a virtual environment in .venv).
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
APT_PACKAGES := libusb-1.0-0 libgl1 libgomp1
PYTEST_ARGS ?=

.PHONY: setup apt demo test lint clean

setup: $(STAMP)

apt:
	@if ! ldconfig -p | grep -q libusb-1.0.so.0 || ! ldconfig -p | grep -q libGL.so.1; then \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get install -y $(APT_PACKAGES) || \
	  ( $$SUDO apt-get update && $$SUDO apt-get install -y $(APT_PACKAGES) ); \
	fi

$(STAMP): requirements.txt setup.py | apt
	python3.11 -m venv $(VENV) 2>/dev/null || python3 -m venv $(VENV)
	$(PY) -m pip install -q -U pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -r requirements.txt
	$(PY) -m pip install -q --no-deps -e .
	touch $(STAMP)

demo: setup
	$(VENV)/bin/hotfloc demo --out demo_out

test: setup
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q $(PYTEST_ARGS); rc=$$?; \
	  if [ $$rc -eq 5 ]; then echo 'pytest collected no tests: failing'; exit 1; fi; exit $$rc

lint: setup
	$(VENV)/bin/ruff check .

clean:
	rm -rf build install log demo_out .pytest_cache
