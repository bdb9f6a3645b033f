# One virtual environment; torch is pinned and installed first (a CPU wheel), then the project.
PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
TORCH ?= torch==2.13.0
# torch's CPU build by default (PyPI's Linux wheel is the CUDA build, gigabytes); for a CUDA build
# give another index, e.g. TORCH_INDEX=https://download.pytorch.org/whl/cu126, or TORCH_FLAGS= for PyPI's
TORCH_INDEX ?= https://download.pytorch.org/whl/cpu
TORCH_FLAGS ?= --extra-index-url $(TORCH_INDEX)
# the project's extras for `make setup`: SETUP_EXTRAS= installs the service alone (the Docker image)
SETUP_EXTRAS ?= [dev]
CHECKPOINT ?= checkpoints/default

.PHONY: setup setup-train test serve checkpoint bench bench-paper bench-service data train dagger grpo decision-head default evaluate lint clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q $(TORCH_FLAGS) $(TORCH)
	$(PY) -m pip install -q -e '.$(SETUP_EXTRAS)'
	touch $@

$(VENV)/.installed-train: $(VENV)/.installed
	$(PY) -m pip install -q -e '.[dev,train,ray]'
	touch $@

setup: $(VENV)/.installed

setup-train: $(VENV)/.installed-train

# the embedded default: the trained checkpoint when it is committed, else a generated one
$(CHECKPOINT)/MANIFEST.json: | $(VENV)/.installed
	$(PY) -m service.cli make-checkpoint --out $(CHECKPOINT)

checkpoint: $(CHECKPOINT)/MANIFEST.json

test: setup-train
	$(PY) -m pytest

serve: setup checkpoint
	$(VENV)/bin/dwam serve --checkpoint $(CHECKPOINT)

bench: setup
	$(PY) benchmarks/engine.py

bench-paper: setup
	$(VENV)/bin/pip install -q -e '.[bench]'
	$(PY) benchmarks/engine.py --paper

bench-service: setup checkpoint
	$(PY) benchmarks/service.py --checkpoint $(CHECKPOINT)

# the trained default, from nothing: logs, VQ-VAE, scenes, three stages, evaluation; every step is
# in the recipe (recipes/default.toml; `python -m training.recipe RECIPE all --print` lists them)
RECIPE ?= recipes/default.toml
RUN ?= runs/default
data: setup-train
	$(PY) -m training.recipe $(RECIPE) data
train: setup-train
	$(PY) -m training.recipe $(RECIPE) train --run $(RUN)
# a DAgger round on the trained model (not part of the default: it did not drive better, see
# README): its own driving forked to the expert, then stage 3 again over both sets of scenes
DRUN ?= $(RUN)-dagger
dagger: setup-train
	$(PY) -m training.dagger --checkpoint $(RUN)/checkpoint --out data/dagger/1 --episodes 30
	mkdir -p $(DRUN) && cp $(RUN)/vq.safetensors $(RUN)/vq_eval.json $(RUN)/stage2.safetensors $(DRUN)/
	$(PY) -m training.dataset --logs data/logs data/offsets data/leadbrake data/speeds data/dagger/1 --run $(DRUN) --splits train
	$(PY) -m training.train --run $(DRUN) --stage 3 --steps 300 3000 1500 --mix 0.4 0.2 0.1 0.1 0.2 --full-noise 0.5 --out $(DRUN)/checkpoint
# post-training (paper 3.2): the stage-3 model (checkpoints/stage3) drives 10 training seeds per
# scenario, forked every second (the GRPO states), then GRPO from it, the test split's evaluation
# and the card into runs/grpo/card (recipes/grpo.toml; training/grpo/)
GRPO_RECIPE ?= recipes/grpo.toml
grpo: setup-train
	$(PY) -m training.recipe $(GRPO_RECIPE) all
# that model's decision head fitted to every decision's outcome over three rounds of driving, the
# validation oracle, both closed loops and the card into runs/decision-head/card
# (recipes/decision-head.toml; training/outcomes.py)
HEAD_RECIPE ?= recipes/decision-head.toml
decision-head: setup-train
	$(PY) -m training.recipe $(HEAD_RECIPE) all
# the default checkpoint: that model with the decision head's scene term, fitted on the states it
# drives into, both closed loops and the card into checkpoints/default (recipes/scene.toml;
# training/scene.py)
DEFAULT_RECIPE ?= recipes/scene.toml
default: setup-train
	$(PY) -m training.recipe $(DEFAULT_RECIPE) all
evaluate: setup-train
	$(PY) -m training.recipe $(RECIPE) evaluate --run $(RUN)

lint: setup
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info
