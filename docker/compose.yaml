# docker compose -f docker/compose.yaml up --build
# The data folder (SQLite file and stored pictures) lives in the `seesay-data` volume.
services:
  seesay:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    ports:
      - "8080:8080"
    volumes:
      - seesay-data:/data
      # Optional: a depth model, mounted read-only; then add SEESAY_DEPTH_MODEL: /models/depth.onnx below.
      # - ./models:/models:ro
    environment:
      SEESAY_API_KEYS: ${SEESAY_API_KEYS:-}
      SEESAY_QUEUE_CAPACITY: ${SEESAY_QUEUE_CAPACITY:-64}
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

volumes:
  seesay-data:
