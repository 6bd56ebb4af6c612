# The local stack as containers: `docker compose -f docker/compose.yaml up --build`
# (or Debian's `docker-compose`). The service commands are the ones `ugvedge up` runs
# (ugvedge_cli/stack.py; tests/cli/test_compose.py keeps the two equal). Configuration is by
# UGVEDGE_* environment variables (ugvedge/config.py); the admin API is published on :8000.
#
# Scans: the UGVs ask the world for their scans over gRPC (World.Scan): a PyBullet
# shared-memory server costs most of a core even when idle and serves one client at a time
# (docs/DECISIONS.md). The UGVs still share the world's IPC namespace (ipc: service:world), as
# the design's shared-memory LiDAR needs, for a PyBullet that serves several clients.

x-ugvedge: &ugvedge
  image: ugvedge:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile
  entrypoint: ["ugvedge"]
  init: true
  stop_grace_period: 15s

x-health: &health
  interval: 5s
  timeout: 4s
  retries: 30
  start_period: 20s

services:
  world:
    <<: *ugvedge
    command: ["world", "--pair", "0", "--no-shm"]
    ipc: shareable
    environment:
      UGVEDGE_SERVICE__HOST: 0.0.0.0
    healthcheck:
      <<: *health
      test: ["CMD", "ugvedge", "health", "world"]

  edge:
    <<: *ugvedge
    command: ["edge"]
    environment:
      UGVEDGE_SERVICE__HOST: 0.0.0.0
      UGVEDGE_PATHS__DB_PATH: /data/ugvedge.sqlite3
    ports:
      - "8000:8000"
    volumes:
      - edge-data:/data
    healthcheck:
      <<: *health
      test: ["CMD", "ugvedge", "health", "edge"]

  proxy:
    <<: *ugvedge
    command: ["proxy"]
    environment:
      UGVEDGE_SERVICE__HOST: 0.0.0.0
      UGVEDGE_SERVICE__EDGE_HOST: edge
    depends_on:
      edge:
        condition: service_healthy
    healthcheck:
      <<: *health
      test: ["CMD", "ugvedge", "health", "proxy"]

  ugv-front:
    <<: *ugvedge
    command: ["ugv", "--role", "front", "--pair", "0", "--scan", "grpc", "--episodes", "5",
              "--seed-offset", "0", "--seed-step", "1"]
    ipc: service:world
    environment: &ugv-env
      UGVEDGE_SERVICE__WORLD_HOST: world
      UGVEDGE_SERVICE__PROXY_HOST: proxy
    depends_on: &ugv-deps
      world:
        condition: service_healthy
      edge:
        condition: service_healthy
      proxy:
        condition: service_healthy

  ugv-rear:
    <<: *ugvedge
    command: ["ugv", "--role", "rear", "--pair", "0", "--scan", "grpc"]
    ipc: service:world
    environment: *ugv-env
    depends_on: *ugv-deps

volumes:
  edge-data:
