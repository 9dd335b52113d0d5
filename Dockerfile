# LAMP service image: the HTTP API (uvicorn) + the viser viewer, CPU-only torch.
#   docker build -t lamp .
#   docker run -p 127.0.0.1:8000:8000 -p 127.0.0.1:8080:8080 -v lamp-data:/data lamp
# On first start with an empty /data the simulated demo site (LAMP_DEMO_PRESET, default
# "small") is built in the background (build time as measured: README); /readyz answers 503
# until it is served, and the volume keeps it for the next start. The demo sensor is simulated.
#
# Layers: the base (pinned tag), torch from the CPU wheel index, then every other dependency
# from requirements/serve.lock (exact versions, sha256-checked), and only then the code, so
# an edit of the code rebuilds only the last layers. Refresh the lock: bash scripts/lock.sh.
FROM python:3.11.7-slim-bookworm

# Where torch and torchvision come from (same versions as the lock; the CPU build).
ARG LAMP_TORCH_INDEX=https://download.pytorch.org/whl/cpu

# MALLOC_ARENA_MAX=2: glibc's per-thread malloc arenas (up to 8 per core) fragment a server that loads
# and evicts many levels from its thread pool; two arenas cut the peak RSS of 50 campus levels under
# LAMP_MAP_MEMORY_MB=512 from 1300 to 1250 MB (benchmarks/results/many_sites_campus_50_arena2.md).
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    MALLOC_ARENA_MAX=2 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    HF_HUB_OFFLINE=1 \
    TRANSFORMERS_OFFLINE=1 \
    LAMP_HOST=0.0.0.0 \
    LAMP_PORT=8000 \
    LAMP_VIEWER_PORT=8080 \
    LAMP_DATA_DIR=/data

WORKDIR /opt/lamp

# 1. torch (CPU build), pinned as in pyproject.toml and the lock.
RUN pip install --index-url "$LAMP_TORCH_INDEX" torch==2.14.1 torchvision==0.29.1

# 2. Everything else the service needs, from the lock without the torch stack (no CUDA libraries).
COPY requirements/serve.lock scripts/lock_without_torch.py /tmp/lock/
RUN python /tmp/lock/lock_without_torch.py /tmp/lock/serve.lock >/tmp/lock/rest.lock \
    && pip install --require-hashes --no-deps -r /tmp/lock/rest.lock \
    && rm -rf /tmp/lock

# 3. The code (its dependencies are installed above; `pip check` proves the set is complete).
COPY pyproject.toml README.md LICENSE alembic.ini ./
COPY lamp_core ./lamp_core
COPY lamp_client ./lamp_client
COPY app ./app
COPY web ./web
COPY migrations ./migrations
RUN pip install --no-deps --no-build-isolation . && pip check
# lamp_build_info{git_sha} in /metrics: docker build --build-arg LAMP_GIT_SHA=$(git rev-parse --short=12 HEAD) .
ARG LAMP_GIT_SHA=unknown
ENV LAMP_GIT_SHA=${LAMP_GIT_SHA}

RUN useradd --create-home --uid 10001 lamp \
    && mkdir -p /data /weights && chown lamp:lamp /data
USER lamp
# /weights: open_clip checkpoints for maps of real images (LAMP_CLIP_CHECKPOINT; docker-compose.yml).
VOLUME ["/data"]
EXPOSE 8000 8080

# Healthy = ready (maps loaded); the long start period covers the first demo build.
HEALTHCHECK --interval=15s --timeout=5s --start-period=1200s --retries=3 \
    CMD python -c "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/readyz' % os.environ.get('LAMP_PORT', '8000'), timeout=4)"

CMD ["lamp", "serve"]
