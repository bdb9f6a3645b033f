#!/bin/bash
cd "$(dirname "$0")/.."
.venv/bin/python -m training.dagger --checkpoint checkpoints/default --out data/dagger/v2 --episodes 30 --workers 2
