# phaser_ros — the two-command promise:
#   make test   create .venv (numpy/scipy/matplotlib, ROS 2 Jazzy wheels, msg_defs
#               built from source, phaser_ros editable) and run the test suite
#   make demo   same set-up, then run `phaser-ros demo`
# Set-up is incremental (stamp files in .venv) and writes only inside the repo:
# .venv, .cache (pip cache + wheelhouse for offline re-creation), build/.

SHELL := bash
.SHELLFLAGS := -euo pipefail -c
.DEFAULT_GOAL := help

PYTHON ?= python3.11
VENV := $(CURDIR)/.venv
VPY := $(VENV)/bin/python
JOBS ?= 2
PYTEST_ARGS ?=
DEMO_ARGS ?=
export PYTHON VENV JOBS
export PIP_CACHE_DIR ?= $(CURDIR)/.cache/pip
export WHEELS ?= $(CURDIR)/.cache/wheels
# (ROS logs and matplotlib's caches go to .venv/var: the venv's _phaser_ros_env.pth
# sets ROS_HOME unless ROS_HOME or ROS_LOG_DIR is set, and MPLCONFIGDIR if unset;
# see tools/install_ament_layout.py)

# Started from a bootstrapped ROS python (of this or another venv)? Then these
# describe that python's libraries; let our venv's bootstrapper recompute them.
ifdef _ROS_WHEELS_BOOTSTRAP_COMPLETE
unexport _ROS_WHEELS_BOOTSTRAP_COMPLETE LD_LIBRARY_PATH
endif

STAMP_DEPS := $(VENV)/.stamp-deps
STAMP_MSGS := $(VENV)/.stamp-msg_defs
STAMP := $(VENV)/.stamp-phaser_ros

.PHONY: help venv test test-core demo reproduce lock colcon-check clean clean-venv distclean

help:
	@echo "make test          set up .venv if needed, run pytest incl. doctests (PYTEST_ARGS=...)"
	@echo "make test-core     the numerical core in under a minute: no ROS/DDS tests (marker ros), no slow ones"
	@echo "make demo          set up .venv if needed, run phaser-ros demo (DEMO_ARGS=...)"
	@echo "make reproduce     set up .venv if needed, run phaser-ros reproduce"
	@echo "make venv          only the set-up (idempotent; fast when done)"
	@echo "make colcon-check  colcon build of msg_defs + phaser_ros in a temp workspace"
	@echo "make lock          rewrite constraints.txt from the current .venv"
	@echo "make clean         remove build/ and out/;  clean-venv: .venv;  distclean: also .cache"

venv: $(STAMP)

$(STAMP_DEPS): requirements.txt constraints.txt tools/setup_deps.sh
	tools/setup_deps.sh
	touch $@

$(STAMP_MSGS): $(STAMP_DEPS) msg_defs/CMakeLists.txt msg_defs/package.xml $(wildcard msg_defs/msg/*.msg) \
		$(wildcard msg_defs/srv/*.srv) \
		tools/build_msg_defs.sh tools/fix_cmake_paths.py
	tools/build_msg_defs.sh
	touch $@

$(STAMP): $(STAMP_MSGS) setup.py setup.cfg package.xml resource/phaser_ros tools/install_ament_layout.py \
		$(wildcard config/*.yaml launch/*.py launch/*.xml launch/*.yaml)
	$(VPY) -m pip install -q --no-deps --no-build-isolation --use-pep517 -e . \
		2> >(grep -v 'is ignored: it is neither a file nor a directory' >&2 || true)
	$(VPY) tools/install_ament_layout.py
	$(VPY) -c 'import numpy, scipy, matplotlib, yaml, rosbags, rclpy, std_msgs.msg, std_srvs.srv, diagnostic_msgs.msg, msg_defs.msg, phaser_ros'
	touch $@
	@echo "venv ready: $(VENV)"

test: venv
	$(VPY) -m pytest -q --doctest-modules tests phaser_ros $(PYTEST_ARGS)

test-core: venv
	$(VPY) -m pytest -q --doctest-modules -m "not ros and not slow" tests phaser_ros $(PYTEST_ARGS)

demo: venv
	$(VENV)/bin/phaser-ros demo $(DEMO_ARGS)

reproduce: venv
	$(VENV)/bin/phaser-ros reproduce $(DEMO_ARGS)

colcon-check: venv
	tools/colcon_check.sh

lock: venv
	$(VPY) tools/lock.py

clean:
	rm -rf build out

clean-venv:
	rm -rf $(VENV)

distclean: clean clean-venv
	rm -rf .cache
