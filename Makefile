# One obvious way to run everything. `make demo` and `make test` set up on their own.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
SOURCES := $(shell find tdsg_ros tdsg_learning launch config -type f \( -name '*.py' -o -name '*.yaml' -o -name '*.json' \) 2>/dev/null) setup.py setup.cfg package.xml
export MUJOCO_GL ?= egl
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST

.PHONY: setup setup-cluster build test test-all lint demo demo-fast bench clean

TF2 := $(VENV)/.tf2_msgs

setup: $(STAMP) $(TF2) install/.built

# Optional extras (Ray for `tdsg bench --backend ray`); the tests exercise them, the demo does not.
CLUSTER := $(VENV)/.cluster
setup-cluster: $(CLUSTER)
$(CLUSTER): $(STAMP) requirements-cluster.txt
	$(PY) -m pip install --quiet -r requirements-cluster.txt
	touch $@

# Reinstall only when the requirements change: a no-op `make setup` takes well under a second.
$(STAMP): requirements.txt setup.py setup.cfg
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	touch $(VENV)/COLCON_IGNORE
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $@

# tf2_msgs (/tf, /tf_static) is not among the ROS wheels: built from its .msg with the wheels' rosidl.
$(TF2): $(STAMP) tools/tf2_msgs/build.py tools/tf2_msgs/TFMessage.msg
	$(PY) tools/tf2_msgs/build.py
	touch $@

# colcon puts the node executables where `ros2 run tdsg_ros <exe>` looks: install/tdsg_ros/lib/tdsg_ros/.
install/.built: $(STAMP) $(SOURCES)
	PATH=$(abspath $(VENV))/bin:$$PATH colcon build --base-paths . --build-base build --install-base install
	touch $@

build: install/.built

test: setup setup-cluster
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q -m "not slow" --durations=15 test

test-all: setup setup-cluster
	$(PY) -m pytest -q test

lint: setup
	$(VENV)/bin/ruff check .

demo: setup
	$(VENV)/bin/tdsg demo

demo-fast: setup
	$(VENV)/bin/tdsg demo --fast

# Every benchmark that runs on its own; benchmarks/direct_goal.py evaluates trained runs given to it
# (see its docstring), benchmarks/ros_loop_all.sh takes a run and an older tree, and
# benchmarks/frame_memory.py a state dataset and 24 GB of disk.
BENCHES = anchors bag_order data expert psi_quality ros_loop subgoals train visual_gcbc
bench: setup
	for b in $(BENCHES); do echo "== benchmarks/$$b.py"; $(PY) benchmarks/$$b.py || exit 1; done

clean:
	rm -rf build install log $(VENV)
