# One virtual environment for everything; torch is pinned and installed first (CPU wheel).
PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
TORCH ?= torch==2.13.0
# extra pip flags for torch, e.g. TORCH_FLAGS="--index-url https://download.pytorch.org/whl/cpu" (Docker)
TORCH_FLAGS ?=
CHECKPOINT ?= checkpoints/default

.PHONY: setup test serve checkpoint bench lint clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q $(TORCH_FLAGS) $(TORCH)
	$(PY) -m pip install -q -e '.[dev]'
	touch $@

setup: $(VENV)/.installed

$(CHECKPOINT)/MANIFEST.json: | $(VENV)/.installed
	$(PY) -m service.cli make-checkpoint --out $(CHECKPOINT)

checkpoint: $(CHECKPOINT)/MANIFEST.json

test: setup
	$(PY) -m pytest

serve: setup checkpoint
	$(VENV)/bin/dwam serve --checkpoint $(CHECKPOINT)

bench: setup
	$(PY) benchmarks/engine.py

lint: setup
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info
