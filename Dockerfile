# CPU image of the discrete-wam service; the same install steps as the README (torch pinned, first).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
RUN apt-get update && apt-get install -y --no-install-recommends make curl && rm -rf /var/lib/apt/lists/* \
    && useradd --create-home --uid 10001 dwam
WORKDIR /app
COPY --chown=dwam:dwam . /app
USER dwam
RUN make setup checkpoint PYTHON=python3 TORCH_FLAGS="--index-url https://download.pytorch.org/whl/cpu"
# --build-arg EXTRAS=ray: the image for Ray Serve and KubeRay (deploy/ray/rayservice.yaml)
ARG EXTRAS=""
RUN if [ -n "$EXTRAS" ]; then .venv/bin/pip install -q -e ".[$EXTRAS]"; fi
ENV DWAM_HOST=0.0.0.0 DWAM_PORT=8000 PATH=/app/.venv/bin:$PATH
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD curl -fsS http://127.0.0.1:8000/readyz || exit 1
# Serving beyond loopback needs DWAM_API_KEY (at least 16 characters): docker run -e DWAM_API_KEY=...
CMD [".venv/bin/dwam", "serve"]
