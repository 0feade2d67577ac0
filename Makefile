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

.PHONY: install demo test bench bench-decoders clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --disable-pip-version-check $(TORCH_INDEX) "$(TORCH_SPEC)"
	$(BIN)/python -c "import torch; print('torch==' + torch.__version__.split('+')[0])" > $(VENV)/constraints.txt
	$(BIN)/python -m pip install -q --disable-pip-version-check -c $(VENV)/constraints.txt -e ".[$(EXTRAS)]"
	@touch $@

# The main job (`wmgen demo`): with the shipped checkpoints and the embedded simulator, drive
# closed-loop routes with a 30° push (expert, BC, world model) and print the metrics table,
# batch-decode an imagined counterfactual, write the safety report, then serve the viewer on
# 127.0.0.1 (Ctrl-C stops it). `make demo DEMO_FLAGS=--no-serve` stops after the report;
# DEMO_FLAGS=--tiny trains its own tiny models first (what CI runs, ~1 minute).
DEMO_FLAGS ?=
demo: install
	$(BIN)/wmgen demo --out $(DEMO_OUT) --overwrite $(DEMO_FLAGS)

# pytest exits 5 when it collects no tests; that is not a failure of the suite.
test: install
	$(BIN)/python -m pytest -q; rc=$$?; if [ $$rc -eq 5 ]; then rc=0; fi; exit $$rc

bench: install
	$(BIN)/python benchmarks/bench_collect.py
	$(BIN)/python benchmarks/bench_sensors.py
	$(BIN)/python benchmarks/bench_expert.py

# Decoder quality on held-out drives (seed 999, never used for training; 4 scenarios x 4 appearances):
# benchmarks/results/decoders.*; the reference rows built from the training drives need data/small256
bench-decoders: install
	$(BIN)/wmgen collect --out out/heldout16 --preset small --episodes 16 --steps 100 --seed 999 \
		--workers 2 --resume --quiet
	$(BIN)/python benchmarks/bench_decoders.py --checkpoint checkpoints/small-wm --data out/heldout16 \
		--diffusion checkpoints/small-wm-diffusion $(if $(wildcard data/small256),--reference-data data/small256)

clean:
	rm -rf $(VENV) out .pytest_cache
