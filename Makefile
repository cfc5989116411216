# Two commands do all the set-up on a fresh clone:
#   make demo   generate the embedded synthetic nuScenes world and check it
#   make test   run the test suite
# Both create .venv from requirements.lock the first time and reuse it afterwards.

PY      ?= python3
VENV    := .venv
VPY     := $(VENV)/bin/python
STAMP   := $(VENV)/.installed
DEMO    ?= out/demo

.PHONY: demo test venv clean

venv: $(STAMP)

$(STAMP): requirements.txt constraints.txt setup.py setup.cfg
	test -x $(VPY) || $(PY) -m venv $(VENV)
	$(VPY) -m pip install --quiet -r requirements.txt -c constraints.txt
	$(VPY) -m pip install --quiet --no-deps --no-build-isolation -e . --config-settings editable_mode=compat
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/oebevseg synth --out $(DEMO)/nuscenes --scenes 4 --samples-per-scene 10 --seed 0 --force
	$(VENV)/bin/oebevseg check-dataset --dataroot $(DEMO)/nuscenes --version v1.0-mini
	$(VENV)/bin/oebevseg render-sample --dataroot $(DEMO)/nuscenes --version v1.0-mini --out $(DEMO)/sample.png

test: $(STAMP)
	$(VPY) -m pytest -q

clean:
	rm -rf $(VENV) out build install log
