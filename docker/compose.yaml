# Past one machine, on one host to try it: Postgres, three replicas and a load
# balancer in front (http://localhost:8080).
#   docker compose -f docker/compose.yaml up --build
# The replicas share the rows (Postgres) and one data folder for the posted
# images and the pictures (the `seesay-data` volume). Across hosts, give them an
# object store instead: SEESAY_BLOB_STORE=s3://bucket/prefix with the AWS_*
# variables (README, "Scaling out").
x-seesay: &seesay
  build:
    context: ..
    dockerfile: docker/Dockerfile
  depends_on:
    postgres:
      condition: service_healthy
  volumes:
    - seesay-data:/data
    # Optional: a depth model, mounted read-only; then add SEESAY_DEPTH_MODEL: /models/depth.onnx below.
    # - ./models:/models:ro
  environment:
    SEESAY_DATABASE_URL: postgres://seesay:${POSTGRES_PASSWORD:-seesay}@postgres:5432/seesay
    SEESAY_API_KEYS: ${SEESAY_API_KEYS:-}
    # Counted across the replicas.
    SEESAY_QUEUE_CAPACITY: ${SEESAY_QUEUE_CAPACITY:-192}
    SEESAY_RUN_LEASE: ${SEESAY_RUN_LEASE:-10s}
    SEESAY_RETENTION: ${SEESAY_RETENTION:-7d}
    SEESAY_SHUTDOWN_GRACE: ${SEESAY_SHUTDOWN_GRACE:-30s}
    SEESAY_DETECTOR: ${SEESAY_DETECTOR:-none}
    SEESAY_VLM: ${SEESAY_VLM:-none}
    # Upstream keys come from the environment only; they are never logged or stored.
    DINOX_API_TOKEN: ${DINOX_API_TOKEN:-}
    ROBOFLOW_API_KEY: ${ROBOFLOW_API_KEY:-}
    OPENAI_API_KEY: ${OPENAI_API_KEY:-}
  stop_grace_period: 40s
  restart: unless-stopped

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: seesay
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-seesay}
      POSTGRES_DB: seesay
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "seesay"]
      interval: 2s
      retries: 30
    restart: unless-stopped

  seesay-1: *seesay
  seesay-2: *seesay
  seesay-3: *seesay

  balancer:
    image: nginx:1.27-alpine
    depends_on: [seesay-1, seesay-2, seesay-3]
    ports:
      - "8080:8080"
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    restart: unless-stopped

volumes:
  seesay-data:
  postgres-data:
