# The inference service: CPU-only torch, headless EGL rendering, shipped models, non-root.
#   docker build -t davenport-service .
#   docker run -p 8000:8000 -e WORKERS=2 -e API_KEY=... davenport-service
#   docker run -p 8000:8000 -e ALLOW_NO_AUTH=1 davenport-service   # open on purpose
# Without API_KEY (or ALLOW_NO_AUTH=1) the image refuses to start: it binds 0.0.0.0.
# tests/test_docker_install.py performs this file's pip steps in a fresh venv and serves from it.
#
# Reproducible: the base image by digest, and every package from requirements.lock by version
# and sha256 (`make lock` writes it). The digest is python:3.11-slim's multi-arch index as
# pinned in public Dockerfiles; no registry is reachable where this was written, so it was
# not re-checked there. A wrong digest fails the build (it pins, it cannot drift). Refresh:
#   docker buildx imagetools inspect python:3.11-slim   (the "Digest:" line)
FROM python:3.11-slim@sha256:a630a63cdb314e2d138a2fca3e375e319e8568346ffafac5b980f888630ac4f1

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl

# EGL + Mesa's software renderer for /episode/video (no GPU, no display needed).
# Versions follow the base image's Debian release; pinning them would break on its updates.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app

# Everything pinned and hash-checked; torch is torch==2.13.0+cpu, which only the CPU index
# has (the default build would pull multi-GB CUDA wheels).
COPY requirements.lock ./
RUN pip install --no-cache-dir --require-hashes -r requirements.lock \
        --extra-index-url https://download.pytorch.org/whl/cpu

COPY pyproject.toml README.md ./
# trainer/ brings its package data along: the paper's test set (trainer/evaluation/testset.npz)
COPY trainer ./trainer
COPY service ./service
# the light client's package (davenport_client, which service.client re-exports)
COPY client ./client
# The project alone: its dependencies are all in the lock, and `pip check` proves it.
RUN pip install --no-cache-dir --no-deps --no-build-isolation . \
    && pip check

COPY models ./models

RUN groupadd --gid 10001 service \
    && useradd --create-home --uid 10001 --gid 10001 --shell /usr/sbin/nologin service
USER 10001:10001

ENV HOST=0.0.0.0 \
    PORT=8000 \
    WORKERS=1 \
    MODELS_DIR=/app/models

EXPOSE 8000

# Readiness (/readyz: started and a model loaded), not only liveness.
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-m", "service.healthcheck"]

# SIGTERM: uvicorn stops accepting, and in-flight requests get GRACEFUL_SHUTDOWN_S (8 s),
# inside `docker stop`'s 10 s before SIGKILL (raise both together: docker stop --time).
STOPSIGNAL SIGTERM
CMD ["python", "-m", "service", "serve"]
