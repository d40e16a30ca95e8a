# OnePose services on one host: Redis (job queue), MinIO (S3 bundle store) + a one-shot bucket job,
# the mapper gRPC server, N mapping workers and the localizer gRPC server.
#
#   docker compose up -d --build             # build deploy/Dockerfile, start everything
#   docker compose ps                        # wait for (healthy)
#   docker compose up -d --scale mapper-worker=4
#
# Local defaults only: override them in a .env file next to this one or in the environment
# (ONEPOSE_AUTH_TOKENS, MINIO_ROOT_USER, MINIO_ROOT_PASSWORD, ...). See deploy/README.md.
name: onepose

x-onepose-image: &onepose-image
  image: ${ONEPOSE_IMAGE:-onepose:latest}
  build:
    context: .
    dockerfile: deploy/Dockerfile

# One configuration for the three OnePose processes (environment variables only).
x-onepose-env: &onepose-env
  ONEPOSE_STORE: s3://onepose-bundles/prod
  ONEPOSE_S3_ENDPOINT: http://minio:9000
  AWS_ACCESS_KEY_ID: ${MINIO_ROOT_USER:-onepose}
  AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:-onepose-local-only}
  AWS_DEFAULT_REGION: ${AWS_DEFAULT_REGION:-us-east-1}
  ONEPOSE_QUEUE: redis://redis:6379/0
  # Comma-separated bearer tokens; the default is for local use only. An empty value disables auth.
  ONEPOSE_AUTH_TOKENS: ${ONEPOSE_AUTH_TOKENS:-local-dev-token}
  ONEPOSE_MAPPER_ADDR: 0.0.0.0:50051
  ONEPOSE_LOCALIZER_ADDR: 0.0.0.0:50052
  ONEPOSE_METRICS_PORT: "9100"
  ONEPOSE_MAX_MESSAGE_BYTES: "8388608"
  ONEPOSE_LOG_LEVEL: ${ONEPOSE_LOG_LEVEL:-INFO}

x-onepose-logging: &onepose-logging
  driver: json-file
  options:
    max-size: 20m
    max-file: "5"

services:
  redis:
    image: redis:7-alpine
    command: ["redis-server", "--appendonly", "yes", "--save", ""]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
      start_period: 5s
    restart: unless-stopped
    deploy:
      resources:
        limits:
          cpus: "0.5"
          memory: 512M
    logging: *onepose-logging

  minio:
    image: ${MINIO_IMAGE:-minio/minio:RELEASE.2025-04-22T22-12-26Z}
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-onepose}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:-onepose-local-only}
    volumes:
      - minio-data:/data
    ports:
      - "127.0.0.1:9001:9001"   # MinIO console, local machine only
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 5s
      retries: 20
      start_period: 5s
    restart: unless-stopped
    deploy:
      resources:
        limits:
          cpus: "1"
          memory: 1G
    logging: *onepose-logging

  # One-shot: creates the bucket of ONEPOSE_STORE, then exits 0.
  minio-init:
    image: ${MINIO_MC_IMAGE:-minio/mc:RELEASE.2025-04-16T18-13-26Z}
    depends_on:
      minio:
        condition: service_healthy
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-onepose}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:-onepose-local-only}
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        mc alias set local http://minio:9000 "$$MINIO_ROOT_USER" "$$MINIO_ROOT_PASSWORD" &&
        mc mb --ignore-existing local/onepose-bundles
    restart: "no"
    logging: *onepose-logging

  mapper:
    <<: *onepose-image
    command: ["python", "-m", "services.mapper"]
    environment:
      <<: *onepose-env
      OMP_NUM_THREADS: "1"
      ONEPOSE_SHUTDOWN_GRACE_S: "45"   # < stop_grace_period
    ports:
      - "50051:50051"
    expose:
      - "9100"
    depends_on:
      redis:
        condition: service_healthy
      minio-init:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "python", "-m", "services.healthcheck", "127.0.0.1:50051", "readiness"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 30s
    stop_grace_period: 60s     # let upload streams finish
    restart: unless-stopped
    deploy:
      resources:
        limits:
          cpus: "1"
          memory: 2G
        reservations:
          cpus: "0.25"
          memory: 512M
    logging: *onepose-logging

  mapper-worker:
    <<: *onepose-image
    command: ["python", "-m", "services.mapper.worker"]
    environment:
      <<: *onepose-env
      OMP_NUM_THREADS: "2"
    expose:
      - "9100"
    depends_on:
      redis:
        condition: service_healthy
      minio-init:
        condition: service_completed_successfully
    # No gRPC port: the process is healthy while it serves its metrics endpoint.
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:9100/metrics', timeout=3)"]
      interval: 15s
      timeout: 5s
      retries: 5
      start_period: 30s
    stop_grace_period: 10m     # RQ warm shutdown: the running mapping job is allowed to finish
    restart: unless-stopped
    deploy:
      replicas: 2
      resources:
        limits:
          cpus: "2"
          memory: 6G
        reservations:
          cpus: "1"
          memory: 2G
    logging: *onepose-logging

  localizer:
    <<: *onepose-image
    command: ["python", "-m", "services.localizer"]
    environment:
      <<: *onepose-env
      ONEPOSE_LOCALIZER_PROCESSES: "2"   # one server process per CPU of the limit, on the one port
      OMP_NUM_THREADS: "1"               # per process
      ONEPOSE_CACHE_BYTES: "805306368"   # 768 MiB bundle cache per process: 2 x (cache + ~1 GiB) < 4G
      ONEPOSE_MAX_STREAMS: "16"          # per process
      ONEPOSE_SHUTDOWN_GRACE_S: "45"   # < stop_grace_period
    ports:
      - "50052:50052"
    expose:
      - "9100"
    depends_on:
      minio-init:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "python", "-m", "services.healthcheck", "127.0.0.1:50052", "readiness"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 30s
    stop_grace_period: 60s     # drain long-lived pose streams
    restart: unless-stopped
    deploy:
      resources:
        limits:
          cpus: "2"
          memory: 4G
        reservations:
          cpus: "1"
          memory: 2560M
    logging: *onepose-logging

volumes:
  redis-data:
  minio-data:
