# Two commands do all the set-up on a fresh clone:
#   make demo   the main job: synthetic world -> bags -> live bev_node -> recorded outputs ->
#               IoU table and pictures (oebevseg demo)
#   make test   run the test suite
#   make test-bench   the benchmark scripts end to end at small sizes (not in make test)
# Both create .venv from requirements.txt + constraints.txt the first time and reuse it afterwards
# (installed by uv with pip's configuration, or by pip: oebevseg_ros/install_requirements.py);
# the venv step also compiles the model's CPU kernels (oebevseg_core/ops/build.py; optional).

PY      ?= python3
VENV    := .venv
VPY     := $(VENV)/bin/python
STAMP   := $(VENV)/.installed
DEMO    ?= out/demo

.PHONY: demo test test-bench venv clean

venv: $(STAMP)

$(STAMP): requirements.txt constraints.txt setup.py setup.cfg oebevseg_ros/install_requirements.py $(wildcard interfaces/*/*.* interfaces/*/msg/*)
	test -x $(VPY) || $(PY) -m venv $(VENV)
	$(VPY) -m oebevseg_ros.install_requirements requirements.txt constraints.txt
	$(VPY) -m pip install --quiet --no-deps --no-build-isolation -e . --config-settings editable_mode=compat
	$(VPY) -m oebevseg_core.ops.build
	$(VPY) -m oebevseg_ros.build_interfaces
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/oebevseg demo --out $(DEMO)

test: $(STAMP)
	$(VPY) -m pytest -q

test-bench: $(STAMP)
	$(VPY) -m pytest -q -m bench

clean:
	rm -rf $(VENV) out build install log
