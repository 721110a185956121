# roadhealth: set-up, tests, demo, benchmarks, and per-stage file targets for one survey.
SHELL := /bin/bash
PY ?= .venv/bin/python
VENV_STAMP := .venv/.installed
STORE ?= $(or $(ROADHEALTH_STORE),store)
SURVEY ?= demo
RH := $(PY) -m flows.cli --store $(STORE)

.PHONY: setup test lint demo bench figures clean-store FORCE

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
	$(PY) -m ruff check flows stages storage bench tests

test: setup lint
	$(PY) -m pytest

demo: setup
	$(RH) demo

bench: setup
	$(PY) -m bench $(AREAS)

# screenshots of each job's recording as it opens (docs/figures/recording_*.png); needs a Vulkan adapter,
# without a GPU Mesa's lavapipe: apt-get install -y mesa-vulkan-drivers (a docs tool, not a test dependency)
figures: setup
	$(PY) -m bench.figures

clean-store:
	rm -rf $(STORE)

# --- per-stage file targets, generated from the pipeline declarations (flows/pipelines.py) ----------
# make potholes INPUT=road.laz SURVEY=s1 STORE=store [P="plane_fit.seed=7 clean.std_ratio=2.5"]
# make survey DRIVE=drive_dir SURVEY=s1 STORE=store        (ingest -> sfm -> dense -> scale -> pothole steps)
# make signs STEREO=kitti_dir SURVEY=s1 STORE=store [GT=truth.parquet DETECTIONS=... RLN_MODEL=... DEPTH_MODEL=...]
# P takes the jobs' -p language (STAGE.KEY=VALUE). $(MK)/<pipeline>/<step>.out lists a step's artifacts;
# Make reruns a step when an input's .out, a source or the step's params change, and the runner skips
# any step whose cache key is unchanged, so these targets and the roadhealth jobs share one cache.
MK := $(STORE)/make/$(SURVEY)
P ?=
INPUT ?=
DRIVE ?=
STEREO ?=
PIPELINE_RULES := .make/pipelines.mk

-include $(PIPELINE_RULES)

$(PIPELINE_RULES): flows/pipelines.py | $(VENV_STAMP)
	@mkdir -p $(@D)
	@$(PY) -m flows.pipelines make-rules > $@.part && mv $@.part $@

define run_step
	@mkdir -p $(@D)
	$(PY) -m flows.pipelines step $(1) $(2) --store $(STORE) --survey $(SURVEY) --outs $(MK)/$(1) \
		$(SOURCES_$(1)) $(addprefix -p ,$(filter $(2).%,$(P))) > $@.part && mv $@.part $@
endef

$(MK)/params.%: FORCE
	@mkdir -p $(MK); echo '$(filter $*.%,$(P))' | cmp -s - $@ || echo '$(filter $*.%,$(P))' > $@

FORCE:
