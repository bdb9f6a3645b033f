#!/bin/bash
# DAgger round 2: v8 drives (slower than the default: its forks should also speed it up)
cd "$(dirname "$0")/.."
.venv/bin/python -m training.dagger --checkpoint runs/v8/checkpoint --out data/dagger/v9 --episodes 30 --workers 2
