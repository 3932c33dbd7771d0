# The inference service: CPU-only torch, headless EGL rendering, shipped models, non-root.
#   docker build -t davenport-service .
#   docker run -p 8000:8000 -e WORKERS=2 -e API_KEY=... davenport-service
# tests/test_docker_install.py performs this file's pip steps in a fresh venv and serves from it.
FROM python:3.11-slim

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

# torch first and from the CPU index: the package's torch==2.13.0 is then already satisfied
# (an open range or the default index would pull a multi-GB CUDA build).
RUN pip install --no-cache-dir torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

COPY pyproject.toml README.md ./
COPY trainer ./trainer
COPY service ./service
RUN pip install --no-cache-dir .

COPY models ./models

RUN groupadd --gid 10001 service \
    && useradd --create-home --uid 10001 --gid 10001 --shell /usr/sbin/nologin service
USER 10001:10001

ENV HOST=0.0.0.0 \
    PORT=8000 \
    WORKERS=1 \
    MODELS_DIR=/app/models

EXPOSE 8000

HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-m", "service.healthcheck"]

CMD ["python", "-m", "service", "serve"]
