# quickseg_ros: everything a user or CI needs, from a fresh machine with Python 3.11 and
# registry access. Each target is incremental: a second run rebuilds only what changed.
#
#   make demo   run the main job on the embedded sample recording
#   make test   run the test suite
#
# Both create or update the project-local virtual environment $(VENV).

PYTHON ?= python3
VENV ?= .venv
VENV_ABS := $(abspath $(VENV))
STAMPS := $(VENV)/.quickseg-stamps
BUILD := build
# The wheels' CMake configs and the ament index live in the venv.
export AMENT_PREFIX_PATH := $(VENV_ABS)
# Keep test and demo traffic on this machine.
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST

MSG_SOURCES := msg_defs/CMakeLists.txt msg_defs/package.xml $(wildcard msg_defs/cmake/*.cmake msg_defs/msg/*.msg msg_defs/srv/*.srv)

.PHONY: all env demo test bench tutor child_start clean distclean

all: env

env: $(STAMPS)/quickseg_ros

$(STAMPS)/deps: requirements.txt
	@test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	$(VENV)/bin/python -m pip install --quiet -r requirements.txt
	@mkdir -p $(STAMPS) && touch $@

$(STAMPS)/quickseg_msgs: $(STAMPS)/deps $(MSG_SOURCES)
	@mkdir -p $(BUILD)
	cmake -S msg_defs -B $(BUILD)/quickseg_msgs -DCMAKE_BUILD_TYPE=Release \
	  -DCMAKE_PREFIX_PATH=$(VENV_ABS) -DCMAKE_INSTALL_PREFIX=$(VENV_ABS) \
	  -DPython3_EXECUTABLE=$(VENV_ABS)/bin/python -DBUILD_TESTING=OFF > $(BUILD)/quickseg_msgs.configure.log \
	  || { cat $(BUILD)/quickseg_msgs.configure.log; exit 1; }
	cmake --build $(BUILD)/quickseg_msgs -j2 > $(BUILD)/quickseg_msgs.build.log \
	  || { tail -50 $(BUILD)/quickseg_msgs.build.log; exit 1; }
	cmake --install $(BUILD)/quickseg_msgs > /dev/null
	$(VENV)/bin/python -c "import quickseg_msgs.msg, quickseg_msgs.srv"
	@touch $@

$(STAMPS)/quickseg_ros: $(STAMPS)/quickseg_msgs setup.py setup.cfg package.xml
	$(VENV)/bin/python -m pip install --quiet --no-deps --no-build-isolation -e .
	@touch $@

demo: env
	$(VENV)/bin/quickseg_demo $(DEMO_ARGS)

test: env
	$(VENV)/bin/python -m pytest test $(PYTEST_ARGS)

bench: env
	$(VENV)/bin/python bench/precision.py
	$(VENV)/bin/python bench/item_store_load.py
	$(VENV)/bin/python bench/compressed_images.py
	$(VENV)/bin/python bench/synthesis_speed.py
	$(VENV)/bin/python bench/tutor_table3.py
	$(VENV)/bin/python bench/child_learning.py
	$(VENV)/bin/python bench/detection_speed.py
	$(VENV)/bin/python bench/forget_item.py
	$(VENV)/bin/python bench/pick_points.py
	$(VENV)/bin/python bench/pick_3d.py

# Retrain the shipped tutor on `known` items only (about 45 minutes on 2 cores).
DATA ?= ../shared/data
tutor: env
	$(VENV)/bin/train_tutor --data $(DATA) --minutes 40 --samples 6000 --backbone resnet18 \
	  --out quickseg_ros/data/tutor.pt

# Pretrain the shipped child starts on `known` items only: the default child's (ResNet-18 at half
# width, from scratch, about 31 minutes), then a ResNet-18 child's (from the shipped tutor's
# backbone, about 27 minutes).
child_start: env
	$(VENV)/bin/pretrain_child --data $(DATA) --minutes 30 --out quickseg_ros/data/child_start.pt
	$(VENV)/bin/pretrain_child --data $(DATA) --minutes 25 --backbone resnet18 --head-channels 128 \
		--out quickseg_ros/data/child_start_resnet18.pt

clean:
	rm -rf $(BUILD)

distclean: clean
	rm -rf $(VENV)
