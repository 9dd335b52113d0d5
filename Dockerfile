# LAMP service image: the HTTP API (uvicorn, one worker) + the viser viewer, CPU torch.
#   docker build -t lamp .
#   docker run -p 127.0.0.1:8000:8000 -p 127.0.0.1:8080:8080 -v lamp-data:/data lamp
# On first start with an empty /data the simulated demo site (LAMP_DEMO_PRESET, default
# "small") is built in the background (build time as measured: README); /readyz answers 503
# until it is served,
# and the volume keeps it for the next start. The demo sensor is simulated.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    HF_HUB_OFFLINE=1 \
    TRANSFORMERS_OFFLINE=1 \
    LAMP_HOST=0.0.0.0 \
    LAMP_PORT=8000 \
    LAMP_VIEWER_PORT=8080 \
    LAMP_DATA_DIR=/data

WORKDIR /opt/lamp

# CPU-only torch first, pinned as in pyproject.toml (never an unpinned torch).
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.14.1 torchvision==0.29.1

COPY pyproject.toml README.md alembic.ini ./
COPY lamp_core ./lamp_core
COPY app ./app
COPY web ./web
COPY migrations ./migrations
# psycopg (v3) for LAMP_DATABASE_URL=postgresql+psycopg://...
RUN pip install . "psycopg[binary]>=3.1"

RUN useradd --create-home --uid 10001 lamp \
    && mkdir -p /data && chown lamp:lamp /data
USER lamp
VOLUME ["/data"]
EXPOSE 8000 8080

# Healthy = ready (maps loaded); the long start period covers the first demo build.
HEALTHCHECK --interval=15s --timeout=5s --start-period=1200s --retries=3 \
    CMD python -c "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/readyz' % os.environ.get('LAMP_PORT', '8000'), timeout=4)"

CMD ["lamp", "serve"]
