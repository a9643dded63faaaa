# posebank runtime image: ONNX Runtime + headless GL rendering, no torch.
#   docker build -t posebank .
#   docker run -p 8000:8000 -e POSEBANK_ADMIN_TOKEN=... -v posebank-data:/data posebank
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    POSEBANK_DATA_DIR=/data \
    POSEBANK_MODEL=/app/models/default \
    NUMBA_CACHE_DIR=/tmp/numba-cache

# Headless GL for template rendering: EGL (Mesa, GPU-less) first, OSMesa as the fallback.
# Versions come from the pinned Debian release of the base image; pinning each package would only
# break the build at every Debian point release.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 libosmesa6 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
# Runtime dependencies, the PostgreSQL client for replicas ([postgres]) and boto3 for an S3 bank store ([s3];
# deploy/, docs/scaling.md), no torch.
COPY pyproject.toml ./
COPY service ./service
RUN pip install --no-cache-dir "./[postgres,s3]" \
    && useradd --system --uid 10001 --home-dir /app --shell /usr/sbin/nologin posebank \
    && mkdir -p /data \
    && chown posebank /data

COPY models/default ./models/default

USER 10001
VOLUME ["/data"]
EXPOSE 8000

HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]

CMD ["posebank", "serve", "--host", "0.0.0.0"]
