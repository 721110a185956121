# roadhealth: set-up, tests, demo, benchmarks, and per-stage file targets for one survey.
SHELL := /bin/bash
PY ?= .venv/bin/python
VENV_STAMP := .venv/.installed
STORE ?= $(or $(ROADHEALTH_STORE),store)
SURVEY ?= demo
RH := $(PY) -m flows.cli --store $(STORE)

.PHONY: setup test lint demo bench clean-store potholes import

setup: $(VENV_STAMP)

# libusb-1.0-0 is the one system library open3d needs; the venv is rebuilt only when pyproject changes.
$(VENV_STAMP): pyproject.toml
	@if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0; then \
		echo "installing libusb-1.0-0 (needed by open3d)"; \
		SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
		$$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null; \
	fi
	@test -x $(PY) || python3.11 -m venv .venv || python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip >/dev/null
	$(PY) -m pip install -q -e '.[dev]'
	$(PY) -m storage.catalog
	@touch $(VENV_STAMP)

lint: setup
	$(PY) -m ruff check flows stages storage tests

test: setup lint
	$(PY) -m pytest

demo: setup
	$(RH) demo

bench: setup
	$(PY) -m flows.bench

clean-store:
	rm -rf $(STORE)

# --- per-stage file targets for one survey: Make reruns what is stale, the runner skips what is cached ---
SURVEY_DIR := $(STORE)/surveys/$(SURVEY)
INPUT ?=

import: $(SURVEY_DIR)/.stamp_import
$(SURVEY_DIR)/.stamp_import: $(INPUT)
	@test -n "$(INPUT)" || (echo "usage: make import INPUT=cloud.laz SURVEY=id STORE=dir" >&2; exit 2)
	$(RH) import $(INPUT) --survey $(SURVEY)
	@mkdir -p $(SURVEY_DIR) && touch $@
