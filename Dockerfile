# CPU image of the discrete-wam service: the service's runtime alone (no tests, training, dev tools),
# installed by the same Makefile steps as the README (torch's CPU wheel first, then the project).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
RUN apt-get update && apt-get install -y --no-install-recommends make curl && rm -rf /var/lib/apt/lists/* \
    && useradd --create-home --uid 10001 dwam && install -d -o dwam -g dwam /app
WORKDIR /app
# .dockerignore keeps tests, training, benchmarks, docs and local runs out
COPY --chown=dwam:dwam . /app
USER dwam
# --build-arg EXTRAS=ray: the image for Ray Serve and KubeRay (deploy/ray/rayservice.yaml)
ARG EXTRAS=""
RUN make setup checkpoint PYTHON=python3 SETUP_EXTRAS="${EXTRAS:+[$EXTRAS]}"
ENV DWAM_HOST=0.0.0.0 DWAM_PORT=8000 PATH=/app/.venv/bin:$PATH
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD curl -fsS http://127.0.0.1:8000/readyz || exit 1
# Bound beyond loopback the service needs an API key of at least 16 characters:
#   docker run -p 8000:8000 -e DWAM_API_KEY=$(openssl rand -hex 16) dwam
CMD [".venv/bin/dwam", "serve"]
