# The local stack as containers: `docker compose -f docker/compose.yaml up --build`
# (or Debian's `docker-compose`). The service commands are the ones `ugvedge up` runs
# (ugvedge_cli/stack.py; tests/cli/test_compose.py keeps the two equal). Configuration is by
# UGVEDGE_* environment variables (ugvedge/config.py); the admin API is published on :8000.
#
# Scans: the UGVs ask the world for their scans over gRPC (World.Scan): a PyBullet
# shared-memory server costs most of a core even when idle and serves one client at a time
# (docs/DECISIONS.md). The UGVs still share the world's IPC namespace (ipc: service:world), as
# the design's shared-memory LiDAR needs, for a PyBullet that serves several clients.
#
# Profile `fleet` (`docker compose -f docker/compose.yaml --profile fleet up --build`) adds two
# edge replicas sharing one PostgreSQL store (edge_service/store.py), one proxy routing pairs
# over both (service.edge_targets: rendezvous hashing by pair over the healthy replicas, so
# both UGVs of a pair reach the same one; uplink_proxy/router.py) and two simulated pairs
# behind it, beside the default stack above (services without a profile always run). The
# admin API of either fleet edge (:8001, :8002) answers for both pairs (docs/SCALING.md); stop
# one edge and its pair moves to the other. The two pairs split 10 seeds as `ugvedge up --pairs
# 2 --episodes 10` does (each world in its own container, so both use pair index 0 and are told
# apart by --pair-id). The store's password is UGVEDGE_PG_PASSWORD (a local default otherwise);
# the database is not published outside the compose network.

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

  # -- profile fleet -------------------------------------------------------------------------
  postgres:
    image: postgres:15
    profiles: [fleet]
    environment:
      POSTGRES_USER: ugvedge
      POSTGRES_DB: ugvedge
      POSTGRES_PASSWORD: ${UGVEDGE_PG_PASSWORD:-ugvedge-local}
    volumes:
      - pg-data:/var/lib/postgresql/data
    healthcheck:
      <<: *health
      test: ["CMD", "pg_isready", "-U", "ugvedge", "-d", "ugvedge", "-h", "127.0.0.1"]

  edge-a:
    <<: *ugvedge
    profiles: [fleet]
    command: ["edge"]
    environment: &fleet-edge-env
      UGVEDGE_SERVICE__HOST: 0.0.0.0
      UGVEDGE_PATHS__DB_PATH: /data/ugvedge.sqlite3  # only its admin token file lives here
      UGVEDGE_PATHS__DB_URL: postgresql://ugvedge@postgres:5432/ugvedge
      PGPASSWORD: ${UGVEDGE_PG_PASSWORD:-ugvedge-local}  # libpq's own, not in the URL
    ports:
      - "8001:8000"
    volumes:
      - edge-a-data:/data
    depends_on: &fleet-edge-deps
      postgres:
        condition: service_healthy
    healthcheck: &edge-health
      <<: *health
      test: ["CMD", "ugvedge", "health", "edge"]

  edge-b:
    <<: *ugvedge
    profiles: [fleet]
    command: ["edge"]
    environment: *fleet-edge-env
    ports:
      - "8002:8000"
    volumes:
      - edge-b-data:/data
    depends_on: *fleet-edge-deps
    healthcheck: *edge-health

  proxy-fleet:
    <<: *ugvedge
    profiles: [fleet]
    command: ["proxy"]
    environment:
      UGVEDGE_SERVICE__HOST: 0.0.0.0
      UGVEDGE_SERVICE__EDGE_TARGETS: '["edge-a:50051", "edge-b:50051"]'
    depends_on:
      edge-a:
        condition: service_healthy
      edge-b:
        condition: service_healthy
    healthcheck:
      <<: *health
      test: ["CMD", "ugvedge", "health", "proxy"]

  world-a:
    <<: *ugvedge
    profiles: [fleet]
    command: ["world", "--pair", "0", "--no-shm"]
    ipc: shareable
    environment: &world-env
      UGVEDGE_SERVICE__HOST: 0.0.0.0
    healthcheck: &world-health
      <<: *health
      test: ["CMD", "ugvedge", "health", "world"]

  world-b:
    <<: *ugvedge
    profiles: [fleet]
    command: ["world", "--pair", "0", "--no-shm"]
    ipc: shareable
    environment: *world-env
    healthcheck: *world-health

  ugv-front-a:
    <<: *ugvedge
    profiles: [fleet]
    command: ["ugv", "--role", "front", "--pair", "0", "--scan", "grpc", "--episodes", "5",
              "--seed-offset", "0", "--seed-step", "2", "--pair-id", "fleet-a"]
    ipc: service:world-a
    environment: &ugv-env-a
      UGVEDGE_SERVICE__WORLD_HOST: world-a
      UGVEDGE_SERVICE__PROXY_HOST: proxy-fleet
    depends_on: &ugv-deps-a
      world-a:
        condition: service_healthy
      proxy-fleet:
        condition: service_healthy

  ugv-rear-a:
    <<: *ugvedge
    profiles: [fleet]
    command: ["ugv", "--role", "rear", "--pair", "0", "--scan", "grpc", "--pair-id", "fleet-a"]
    ipc: service:world-a
    environment: *ugv-env-a
    depends_on: *ugv-deps-a

  ugv-front-b:
    <<: *ugvedge
    profiles: [fleet]
    command: ["ugv", "--role", "front", "--pair", "0", "--scan", "grpc", "--episodes", "5",
              "--seed-offset", "1", "--seed-step", "2", "--pair-id", "fleet-b"]
    ipc: service:world-b
    environment: &ugv-env-b
      UGVEDGE_SERVICE__WORLD_HOST: world-b
      UGVEDGE_SERVICE__PROXY_HOST: proxy-fleet
    depends_on: &ugv-deps-b
      world-b:
        condition: service_healthy
      proxy-fleet:
        condition: service_healthy

  ugv-rear-b:
    <<: *ugvedge
    profiles: [fleet]
    command: ["ugv", "--role", "rear", "--pair", "0", "--scan", "grpc", "--pair-id", "fleet-b"]
    ipc: service:world-b
    environment: *ugv-env-b
    depends_on: *ugv-deps-b

volumes:
  edge-data:
  edge-a-data:
  edge-b-data:
  pg-data:
