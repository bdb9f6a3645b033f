#!/bin/bash
# resume v22's stage 3 once v21's validation screen is written
cd "$(dirname "$0")/.."
while [ ! -f runs/v21/eval_val8/report.json ]; do sleep 10; done
kill -CONT $(pgrep -f "training.train --run runs/v22")
