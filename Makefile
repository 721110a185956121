# roadhealth: set-up, tests, demo, benchmarks, and per-stage file targets for one survey.
SHELL := /bin/bash
PY ?= .venv/bin/python
VENV_STAMP := .venv/.installed
STORE ?= $(or $(ROADHEALTH_STORE),store)
SURVEY ?= demo
RH := $(PY) -m flows.cli --store $(STORE)

.PHONY: setup test lint demo bench clean-store potholes survey FORCE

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

clean-store:
	rm -rf $(STORE)

# --- per-stage file targets for one survey ------------------------------------------------------
# make potholes INPUT=road.laz SURVEY=s1 STORE=store [PARAMS_clean="-p std_ratio=2.5" ...]
# make survey DRIVE=drive_dir SURVEY=s1 STORE=store    (ingest -> sfm -> dense -> scale -> the pothole stages)
# Each stage's .out file lists its output artifacts; Make reruns a stage when its inputs' .out files
# or its PARAMS_<stage> change, and the runner itself skips any stage whose cache key is unchanged.
MK := $(STORE)/make/$(SURVEY)
INPUT ?=
DRIVE ?=
# the stage whose "cloud" output the pothole stages start from
SOURCE_STAGE ?= pointcloud_import
out_of = $$(awk -F'\t' '$$1=="$(2)"{print $$2}' $(MK)/$(1).out)

define run_stage
	@mkdir -p $(MK)
	$(PY) -m stages.$(1) --store $(STORE) --survey $(SURVEY) $(2) $(PARAMS_$(1)) > $@.part && mv $@.part $@
	@cat $@
endef

$(MK)/params.%: FORCE
	@mkdir -p $(MK); echo '$(PARAMS_$*)' | cmp -s - $@ || echo '$(PARAMS_$*)' > $@

$(MK)/pointcloud_import.out: $(INPUT) $(MK)/params.pointcloud_import | setup
	@test -n "$(INPUT)" || (echo "usage: make potholes INPUT=cloud.laz SURVEY=id STORE=dir" >&2; exit 2)
	$(call run_stage,pointcloud_import,--source $(INPUT))
$(MK)/ingest.out: $(DRIVE) $(MK)/params.ingest | setup
	@test -n "$(DRIVE)" || (echo "usage: make survey DRIVE=drive_dir SURVEY=id STORE=dir" >&2; exit 2)
	$(call run_stage,ingest,--drive $(DRIVE))
$(MK)/sfm.out: $(MK)/ingest.out $(MK)/params.sfm
	$(call run_stage,sfm,--frames $(call out_of,ingest,frames))
$(MK)/dense.out: $(MK)/sfm.out $(MK)/params.dense
	$(call run_stage,dense,--frames $(call out_of,ingest,frames) --cameras $(call out_of,sfm,cameras) --sparse $(call out_of,sfm,sparse))
$(MK)/scale.out: $(MK)/dense.out $(MK)/params.scale
	$(call run_stage,scale,--cloud $(call out_of,dense,cloud) --cameras $(call out_of,sfm,cameras) --frames $(call out_of,ingest,frames))

$(MK)/clean.out: $(MK)/$(SOURCE_STAGE).out $(MK)/params.clean
	$(call run_stage,clean,--cloud $(call out_of,$(SOURCE_STAGE),cloud))
$(MK)/level.out: $(MK)/clean.out $(MK)/params.level
	$(call run_stage,level,--cloud $(call out_of,clean,cloud))
$(MK)/road_isolate.out: $(MK)/clean.out $(MK)/level.out $(MK)/params.road_isolate
	$(call run_stage,road_isolate,--cloud $(call out_of,clean,cloud) --transform $(call out_of,level,transform))
ROAD = --cloud $(call out_of,road_isolate,cloud) --transform $(call out_of,level,transform)
$(MK)/tiles.out: $(MK)/road_isolate.out $(MK)/params.tiles
	$(call run_stage,tiles,$(ROAD))
$(MK)/plane_fit.out: $(MK)/tiles.out $(MK)/params.plane_fit
	$(call run_stage,plane_fit,$(ROAD) --tiles $(call out_of,tiles,tiles))
$(MK)/pothole_detect.out: $(MK)/plane_fit.out $(MK)/params.pothole_detect
	$(call run_stage,pothole_detect,$(ROAD) --tiles $(call out_of,tiles,tiles) --planes $(call out_of,plane_fit,planes))
$(MK)/heatmap.out: $(MK)/pothole_detect.out $(MK)/params.heatmap
	$(call run_stage,heatmap,--grid $(call out_of,pothole_detect,grid) --potholes $(call out_of,pothole_detect,potholes))

potholes: $(MK)/heatmap.out
	@echo "potholes: $$(awk -F'\t' '$$1=="potholes"{print $$2}' $(MK)/pothole_detect.out)"

survey:
	$(MAKE) potholes SOURCE_STAGE=scale DRIVE=$(DRIVE) SURVEY=$(SURVEY) STORE=$(STORE)

FORCE:
