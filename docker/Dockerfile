# One image for every ugvedge service (world, edge, proxy, ugv): `ugvedge <service>`.
# Build from the repository root:  docker build -f docker/Dockerfile -t ugvedge:latest .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# CPU torch first, from the CPU wheel index, so the package install below does not pull CUDA.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0

WORKDIR /app
# Dependencies are pinned in pyproject.toml; copy it first so code edits keep this layer cached.
COPY pyproject.toml README.md ./
COPY ugvedge ugvedge
COPY ugvedge_cli ugvedge_cli
COPY simulator simulator
COPY ugv_client ugv_client
COPY edge_service edge_service
COPY uplink_proxy uplink_proxy
COPY training training
COPY proto proto
RUN pip install .
# The shipped artifacts (models/manifest.json + files): trained defaults load with no flag.
COPY models models

# Non-root: the services need no privileges; the edge's SQLite file and run outputs go to /data.
RUN useradd --create-home --uid 10001 ugvedge && mkdir -p /data && chown ugvedge /data
USER ugvedge
ENV UGVEDGE_PATHS__MODELS_DIR=/app/models \
    UGVEDGE_PATHS__DB_PATH=/data/ugvedge.sqlite3 \
    UGVEDGE_PATHS__RUNS_DIR=/data/runs \
    UGVEDGE_SERVICE__HOST=0.0.0.0

ENTRYPOINT ["ugvedge"]
CMD ["--help"]
