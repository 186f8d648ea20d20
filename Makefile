# leafbot: `make demo` runs the whole simulated system, `make test` runs the tests.
# Both do all set-up first (a .venv in this checkout, the Python packages, the system
# libraries); `make setup` does the set-up alone. Re-running is quick when nothing changed.

PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.leafbot-installed
SYSSTAMP := $(VENV)/.leafbot-sysdeps
DEMO_ARGS ?=
PYTEST_ARGS ?=

# Debian packages: libusb for Open3D, EGL and Mesa's software OpenGL for the synthetic
# camera's rasteriser, g++ and make for the cutter firmware's host build, docker-compose to
# validate the compose file, iproute2 for the multi-host tests.
DEB_PACKAGES := libusb-1.0-0 libegl1 libegl-mesa0 libgl1-mesa-dri g++ make iproute2

.PHONY: setup demo test lint format schemas clean sysdeps

setup: $(STAMP) $(SYSSTAMP)

$(VENV)/bin/python:
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' || \
	  { echo "leafbot needs Python >= 3.11; set PYTHON=/path/to/python3.11"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

# pyrealsense2 ships wheels for x86_64 Linux only; elsewhere its tests skip.
$(STAMP): pyproject.toml $(VENV)/bin/python
	extras=all,dev; [ "$$(uname -m)" = x86_64 ] && extras=$$extras,realsense; \
	$(BIN)/python -m pip install -q -e ".[$$extras]"
	@touch $(STAMP)

$(SYSSTAMP): Makefile
	@missing=""; \
	ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || missing="$$missing libusb-1.0-0"; \
	ldconfig -p 2>/dev/null | grep -q 'libEGL.so.1' || missing="$$missing libegl1"; \
	ldconfig -p 2>/dev/null | grep -q 'libEGL_mesa.so.0' || missing="$$missing libegl-mesa0"; \
	{ ls /usr/lib/*/dri/swrast_dri.so || ls /usr/lib/*/dri/libdril_dri.so; } >/dev/null 2>&1 || \
	  missing="$$missing libgl1-mesa-dri"; \
	command -v g++ >/dev/null || missing="$$missing g++"; \
	command -v ip >/dev/null || missing="$$missing iproute2"; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = "0" ]; then \
	    echo "installing system packages:$$missing"; \
	    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing) >/dev/null || exit 1; \
	  else \
	    echo "leafbot needs system packages:$$missing"; \
	    echo "run:  sudo apt-get install -y$$missing"; \
	    exit 1; \
	  fi; \
	fi
	@touch $(SYSSTAMP)

sysdeps: $(SYSSTAMP)

demo: setup
	$(BIN)/leafbot demo $(DEMO_ARGS)

test: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest tests/unit -q $(PYTEST_ARGS)
	$(BIN)/python -m pytest tests/integration -q -m "not system" $(PYTEST_ARGS)
	@if [ "$$(id -u)" = "0" ] && ls tests/system/test_*.py >/dev/null 2>&1; then \
	  $(BIN)/python -m pytest tests/system -q -m system $(PYTEST_ARGS); \
	else echo "system tests skipped (need root and tests/system)"; fi

lint:
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format:
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

schemas:
	$(BIN)/python -m leafbot.schemas.jsonschema_gen

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
