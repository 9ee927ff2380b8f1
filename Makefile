# impact_sim_ros: development set-up without a ROS installation.
#
#   make venv    .venv/ with ROS 2 Jazzy wheels, the pinned tools and this package (editable),
#                and the integrator kernel compiled into its cache
#   make test    the whole test suite (pytest test/)
#   make lint    only the linter tests (flake8, pep257)
#   make run     the closed loop as ROS 2 nodes (case 3, lockstep, 20 s) into runs/<stamp>-case3/
#   make bench   benchmarks/run_all.py
#   make soak    10 min of the recorded realtime loop at 1 kHz (benchmarks/soak.py)
#   make test-data  re-record test/data/: lockstep logs of cases 2, 3, 5 (2.5 s each)
#   make clean   build and run artefacts; `make distclean` also removes .venv/

SHELL := /bin/bash
.DEFAULT_GOAL := help

PYTHON ?= python3.11
VENV := .venv
VENV_PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
SHARE := $(VENV)/share/impact_sim_ros
EXECUTABLES := impact-sim plant controller recorder scene bridge
PYTEST_ARGS ?=
# The integrator kernel compiled into its cache (integrate/__pycache__), once per change of it.
KERNEL_CACHE := $(VENV)/.kernel-cache
KERNEL_SOURCES := $(wildcard impact_sim_ros/model/integrate/*.py)

# ament_index_python (rclpy, our data files) looks packages up in AMENT_PREFIX_PATH: the venv is
# the prefix the ROS wheels and this package's share/ files are installed into.
# A prefix already named (a ROS installation, the ROS tools of .ci/run) stays behind it.
VENV_ENV := AMENT_PREFIX_PATH=$(CURDIR)/$(VENV)$${AMENT_PREFIX_PATH:+:$$AMENT_PREFIX_PATH}

# Re-install when a dependency list or the packaging changes (the files of config/ and launch/
# are linked into the venv, so editing them needs no re-install; creating or removing one does:
# that changes the directory's time).
INSTALL_INPUTS := requirements/ros-jazzy.txt requirements/dev.txt setup.py setup.cfg package.xml \
	resource/impact_sim_ros $(wildcard config) $(wildcard launch)

.PHONY: help venv test lint run bench soak test-data clean distclean

help:
	@sed -n 's/^#   //p' Makefile

venv: $(STAMP) $(KERNEL_CACHE)

$(STAMP): $(INSTALL_INPUTS)
	@test -x $(VENV_PY) || $(PYTHON) -m venv $(VENV)
	@# colcon must not take the venv's contents for packages of a workspace.
	@touch $(VENV)/COLCON_IGNORE
	$(VENV_PY) -m pip install --quiet -r requirements/ros-jazzy.txt -r requirements/dev.txt
	@# --use-pep517: an editable wheel (console scripts in .venv/bin) instead of
	@# `setup.py develop`, which would honour setup.cfg's [develop] script_dir (ROS layout).
	$(VENV_PY) -m pip install --quiet --no-deps --no-build-isolation --use-pep517 -e .
	@# An editable wheel leaves out setup.py's data_files: lay out the ament index entry and
	@# share/impact_sim_ros/ by hand, as symlinks (like `colcon build --symlink-install`).
	@mkdir -p $(VENV)/share/ament_index/resource_index/packages $(SHARE)
	@touch $(VENV)/share/ament_index/resource_index/packages/impact_sim_ros
	@ln -sfn $(CURDIR)/package.xml $(SHARE)/package.xml
	@# The executables where `ros2 run` and `impact-sim run` look: <prefix>/lib/<package>/.
	@mkdir -p $(VENV)/lib/impact_sim_ros
	@for exe in $(EXECUTABLES); do ln -sfn ../../bin/$$exe $(VENV)/lib/impact_sim_ros/$$exe; done
	@# A real directory of links to the files, as colcon lays it out: `ros2 launch PACKAGE FILE`
	@# looks for FILE with os.walk, which does not enter a linked directory.
	@for dir in config launch; do \
	  rm -rf $(SHARE)/$$dir; \
	  if [ -d $$dir ]; then \
	    mkdir $(SHARE)/$$dir; \
	    for file in $$dir/*; do test ! -f $$file || ln -s $(CURDIR)/$$file $(SHARE)/$$file; done; \
	  fi; \
	done
	@touch $@

# numba compiles the kernel at its first call (about a minute): here, not in every node and test.
$(KERNEL_CACHE): $(STAMP) $(KERNEL_SOURCES)
	$(VENV_ENV) $(VENV_PY) -m impact_sim_ros.model.integrate.warm
	@touch $@

test: $(STAMP) $(KERNEL_CACHE)
	$(VENV_ENV) $(VENV_PY) -m pytest test/ -q -rfEs $(PYTEST_ARGS)

lint: $(STAMP)
	$(VENV_ENV) $(VENV_PY) -m pytest test/ -q -rfE -m linter $(PYTEST_ARGS)

run: RUN_ARGS ?= --case 3 --mode lockstep
run: $(STAMP) $(KERNEL_CACHE)
	$(VENV_ENV) $(VENV)/bin/impact-sim run $(RUN_ARGS)

bench: $(STAMP) $(KERNEL_CACHE)
	$(VENV_ENV) $(VENV_PY) benchmarks/run_all.py

soak: $(STAMP) $(KERNEL_CACHE)
	$(VENV_ENV) $(VENV_PY) benchmarks/soak.py

# The logs the tests replay (test/test_recorded_logs.py): recorded by this package's own nodes
# through `impact-sim run`, lockstep so that their states are the core's sampled simulation.
TEST_DATA_CASES := 2 3 5
TEST_DATA_DURATION := 2.5
TEST_DATA_TMP := build/test-data

test-data: $(STAMP) $(KERNEL_CACHE)
	rm -rf $(TEST_DATA_TMP)
	@mkdir -p test/data
	@set -e; for case in $(TEST_DATA_CASES); do \
	  $(VENV_ENV) $(VENV)/bin/impact-sim run --case $$case --mode lockstep \
	    --duration $(TEST_DATA_DURATION) --out $(TEST_DATA_TMP)/case$$case; \
	  cp $(TEST_DATA_TMP)/case$$case/recording.mcap test/data/case$$case-lockstep.mcap; \
	done
	rm -rf $(TEST_DATA_TMP)

clean:
	rm -rf runs build install log bench-results.json .pytest_cache .hypothesis *.egg-info
	find . -path ./$(VENV) -prune -o -name __pycache__ -type d -prune -exec rm -rf {} +

distclean: clean
	rm -rf $(VENV)
