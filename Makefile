# Two commands on a fresh machine: `make demo` (a simulated indoor flight) and `make test`.
# Both create or refresh .venv and install what they need, system packages included.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
SYSTEM_PACKAGES := libusb-1.0-0 libgl1 libgomp1
CODE := common onboard groundstation sim tests

.PHONY: demo test lint bench system clean

# pyrealsense2 and open3d load libusb at import time; open3d needs libGL and OpenMP.
system:
	@missing=""; for p in $(SYSTEM_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages:$$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi

$(STAMP): pyproject.toml
	$(MAKE) system
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	$(BIN)/forkpath export >/dev/null  # the planner's OpenVINO exports of the shipped weights, made once here
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/forkpath demo

# ruff (lint and format, line length 120: pyproject.toml) and mypy; also run by pre-commit (.pre-commit-config.yaml)
lint: $(STAMP)
	$(BIN)/ruff check $(CODE)
	$(BIN)/ruff format --check $(CODE)
	$(BIN)/mypy

test: lint
	$(BIN)/pytest

bench: $(STAMP)
	$(BIN)/forkpath bench all

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
