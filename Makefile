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

.PHONY: setup setup-train test serve checkpoint bench bench-paper bench-service data train dagger grpo evaluate lint clean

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

# the trained default, from nothing: logs, VQ-VAE, scenes, three stages, evaluation
RUN ?= runs/default
data: setup-train
	$(PY) -m training.collect --out data/logs --episodes 80
	$(PY) -m training.collect --out data/logs --episodes 20 --first-seed 80 --perturb
	$(PY) -m training.collect --out data/logs --episodes 20 --first-seed 100 --perturb --push-scale 0.3
	$(PY) -m training.offsets --out data/offsets --episodes 24 --first-seed 400 --every 1.0
	$(PY) -m training.collect --out data/leadbrake --episodes 48 --first-seed 600 --lead-brake --headway 0.6 1.5 \
		--scenarios highway-sparse highway-dense highway-3lane merge
	$(PY) -m training.collect --out data/speeds --episodes 48 --first-seed 700 --speed-range 3.5 8.5 --scenarios roundabout
	$(PY) -m training.collect --out data/speeds --episodes 48 --first-seed 700 --speed-range 3.5 7.5 --scenarios racetrack
# stage 1 and a first stage 2 on the logs alone; stage 2 again from it and stage 3 with the logs at
# 50% of the batches, the lane-offset logs at 20%, the braking-lead logs at 10% and the drawn-speed
# logs at 20%, half of the rows planned from fully corrupted actions (--full-noise), as plan() starts
MIX = --mix 0.5 0.2 0.1 0.2 --full-noise 0.5
train: setup-train
	$(PY) -m training.vq --logs data/logs --run $(RUN) --steps 1500 --batch 16
	$(PY) -m training.dataset --logs data/logs data/offsets data/leadbrake data/speeds --run $(RUN)
	$(PY) -m training.train --run $(RUN) --stage 1 --steps 300 3000 1500 --mix 1 0 0 0
	mkdir -p $(RUN)/logs-only && ln -sf ../scenes_train.npz ../stage1.safetensors ../vq.safetensors $(RUN)/logs-only/
	$(PY) -m training.train --run $(RUN)/logs-only --stage 2 --steps 300 3000 1500 --mix 1 0 0 0
	$(PY) -m training.train --run $(RUN) --stage 2 --steps 300 3000 1500 --init $(RUN)/logs-only/stage2.safetensors $(MIX)
	$(PY) -m training.train --run $(RUN) --stage 3 --steps 300 3000 1500 $(MIX) --out $(RUN)/checkpoint
# a DAgger round on the trained model (not part of the default: it did not drive better, see
# README): its own driving forked to the expert, then stage 3 again over both sets of scenes
DRUN ?= $(RUN)-dagger
dagger: setup-train
	$(PY) -m training.dagger --checkpoint $(RUN)/checkpoint --out data/dagger/1 --episodes 30
	mkdir -p $(DRUN) && cp $(RUN)/vq.safetensors $(RUN)/vq_eval.json $(RUN)/stage2.safetensors $(DRUN)/
	$(PY) -m training.dataset --logs data/logs data/offsets data/leadbrake data/speeds data/dagger/1 --run $(DRUN) --splits train
	$(PY) -m training.train --run $(DRUN) --stage 3 --steps 300 3000 1500 --mix 0.4 0.2 0.1 0.1 0.2 --full-noise 0.5 --out $(DRUN)/checkpoint
# post-training (paper 3.2): the stage-3 model drives 10 training seeds per scenario, forked every
# second (the GRPO states), then GRPO from it with the decision-following term (training/grpo.py)
GRPO_INIT ?= $(RUN)/checkpoint
GRPO_RUN ?= runs/grpo
grpo: setup-train
	$(PY) -m training.dagger --checkpoint $(GRPO_INIT) --out data/grpo/states0 --episodes 10 --first-seed 1000 \
		--seconds 20 --fork-every 1.0
	$(PY) -m training.grpo --init $(GRPO_INIT) --states data/grpo/states0 --run $(GRPO_RUN) --out $(GRPO_RUN)/checkpoint \
		--steps 100 --follow 0 --follow-steps 0 --argmax-share 1.0 --lr 1e-3 --warmup 5 --inner 4 --penalty 0.5 \
		--normalise --eval-every 20
EVAL ?= $(RUN)
evaluate: setup-train
	$(PY) -m training.evaluate --checkpoint $(EVAL)/checkpoint --logs data/logs --run $(EVAL) --out $(EVAL)/eval

lint: setup
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info
