#!/usr/bin/env bash
# The Dockerfile's steps where no container engine can run (this machine cannot pull a base image):
# as an unprivileged user `dwam` in a scratch /app, the files the image gets (.dockerignore applied),
# `make setup checkpoint` with the service alone, then the image's CMD on 127.0.0.1 answering
# /readyz and a plan of examples/. Needs root (it makes the user). Usage: deploy/check_image_steps.sh [DIR]
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
SCRATCH=${1:-$(mktemp -d)}
PORT=${PORT:-8765}
id dwam >/dev/null 2>&1 || useradd --create-home --uid 10001 dwam
install -d -o dwam -g dwam "$SCRATCH" "$SCRATCH/app"  # WORKDIR /app, owned by the user
# COPY --chown=dwam:dwam . /app: the tracked and untracked files that .dockerignore does not name
cd "$ROOT"
patterns=$(grep -v '^#' .dockerignore | sed 's#^\*\*/##; s#/$##' | grep -v '^$')
git ls-files -co --exclude-standard | while read -r f; do
  skip=0
  for p in $patterns; do
    case "$f" in $p|$p/*|*/$p|*/$p/*) skip=1; break ;; esac
  done
  [ "$skip" = 1 ] || echo "$f"
done | tar -cf - -T - | runuser -u dwam -- tar -xf - -C "$SCRATCH/app"
cd "$SCRATCH/app"
echo "image files: $(find . -type f | wc -l) ($(du -sh . | cut -f1)); tests/training/experiments present: $(ls -d tests training experiments 2>/dev/null | wc -l)"
# RUN make setup checkpoint PYTHON=python3 SETUP_EXTRAS="" (TORCH_FLAGS= here: this machine's pip has
# torch's CPU wheel on its disk; the image takes it from PyTorch's CPU index, the Makefile's default)
runuser -u dwam -- make setup checkpoint PYTHON=python3.11 SETUP_EXTRAS= TORCH_FLAGS=
runuser -u dwam -- .venv/bin/pip list 2>/dev/null | grep -iE "^(torch|pytest|ruff|schemathesis|highway-env|ray) " || true
# CMD [".venv/bin/dwam", "serve"] (on loopback here; the image binds 0.0.0.0 with DWAM_API_KEY)
runuser -u dwam -- env DWAM_PORT="$PORT" .venv/bin/dwam serve --log-level warning &
server=$!
trap 'kill $server 2>/dev/null || true' EXIT
for _ in $(seq 120); do curl -fsS "http://127.0.0.1:$PORT/readyz" >/dev/null 2>&1 && break; sleep 1; done
curl -fsS "http://127.0.0.1:$PORT/readyz"; echo
curl -fsS "http://127.0.0.1:$PORT/v1/plan" -H 'content-type: application/json' -d @examples/merge/plan.json \
  | python3 -c "import json, sys; a = json.load(sys.stdin); print('plan ends at', a['results'][0]['samples'][0]['poses'][-1])"
runuser -u dwam -- .venv/bin/dwam example-scene --example roundabout --out /tmp/dwam-image-check.json
echo "image steps: ok"
