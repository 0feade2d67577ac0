# wmgen set-up and the two commands the README opens with.
#   make demo   create .venv, install, run the main job on the embedded default
#   make test   create .venv, install, run the test suite
# PyTorch goes in first and is pinned for everything after it, so no package can
# swap it for a multi-GB CUDA build. For a CUDA machine, override, e.g.:
#   make test TORCH_SPEC=torch==2.13.0 TORCH_INDEX="--index-url https://download.pytorch.org/whl/cu126"

PYTHON      ?= python3
VENV        ?= .venv
TORCH_SPEC  ?= torch==2.13.0
TORCH_INDEX ?=
EXTRAS      ?= all,test
BIN         := $(VENV)/bin
STAMP       := $(VENV)/.wmgen-installed
DEMO_OUT    ?= out/demo

.PHONY: install demo test bench clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --disable-pip-version-check $(TORCH_INDEX) "$(TORCH_SPEC)"
	$(BIN)/python -c "import torch; print('torch==' + torch.__version__.split('+')[0])" > $(VENV)/constraints.txt
	$(BIN)/python -m pip install -q --disable-pip-version-check -c $(VENV)/constraints.txt -e ".[$(EXTRAS)]"
	@touch $@

# The main job, as far as it has landed: collect a small dataset with the privileged expert in
# 2 worker processes, validate and summarise it, then drive the shipped world-model checkpoint
# closed loop (from its own rendered sensors) with a 30° steering push, beside the expert.
demo: install
	$(BIN)/wmgen collect --out $(DEMO_OUT)/data --preset tiny --scenarios highway,roundabout,racetrack \
		--episodes 6 --steps 80 --workers 2 --seed 0 --resume --rerun $(DEMO_OUT)/data.rrd
	$(BIN)/wmgen info $(DEMO_OUT)/data
	$(BIN)/wmgen eval --expert --scenarios highway,roundabout --seeds 1 --episodes 1 --steps 150 \
		--disturb 30@50:3 --out $(DEMO_OUT)/expert.json --quiet > /dev/null
	$(BIN)/wmgen eval --checkpoint checkpoints/small-wm --scenarios highway,roundabout --seeds 1 --episodes 1 \
		--steps 150 --disturb 30@50:3 --out $(DEMO_OUT)/wm.json --quiet > /dev/null
	$(BIN)/wmgen compare $(DEMO_OUT)/expert.json $(DEMO_OUT)/wm.json

# pytest exits 5 when it collects no tests; that is not a failure of the suite.
test: install
	$(BIN)/python -m pytest -q; rc=$$?; if [ $$rc -eq 5 ]; then rc=0; fi; exit $$rc

bench: install
	$(BIN)/python benchmarks/bench_collect.py
	$(BIN)/python benchmarks/bench_sensors.py
	$(BIN)/python benchmarks/bench_expert.py

clean:
	rm -rf $(VENV) out .pytest_cache
