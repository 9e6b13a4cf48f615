# seesay: the service in a container. Build from the repository root:
#   docker build -f docker/Dockerfile -t seesay .
# (Not built on the development machine, which has no Docker.)

# 1. The binary.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock build.rs ./
COPY src ./src
COPY migrations ./migrations
COPY benches ./benches
# Compiled in: the pictures' font and the shipped detector (YOLOX-nano, used by
# the default --detector auto, since the image has ONNX Runtime).
COPY assets ./assets
COPY models ./models
RUN cargo build --release --locked --bin seesay

# 2. ONNX Runtime from the onnxruntime wheel on PyPI (not a CDN): only the shared library.
FROM python:3.11-slim-bookworm AS onnxruntime
ARG ORT_VERSION=1.31.1
RUN pip download --no-deps --only-binary=:all: --platform manylinux_2_28_x86_64 \
        --python-version 3.11 "onnxruntime==${ORT_VERSION}" -d /wheel \
    && python -c "import glob, zipfile; \
w = zipfile.ZipFile(glob.glob('/wheel/*.whl')[0]); \
name = next(n for n in w.namelist() if n.startswith('onnxruntime/capi/libonnxruntime.so')); \
open('/libonnxruntime.so', 'wb').write(w.read(name))"

# 3. The runtime image.
FROM debian:bookworm-slim
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates curl \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --home-dir /data seesay \
    && mkdir -p /data && chown seesay /data
COPY --from=build /src/target/release/seesay /usr/local/bin/seesay
COPY --from=onnxruntime /libonnxruntime.so /usr/local/lib/libonnxruntime.so
ENV ORT_DYLIB_PATH=/usr/local/lib/libonnxruntime.so \
    SEESAY_BIND=0.0.0.0:8080 \
    SEESAY_DATA_DIR=/data \
    SEESAY_LOG_FORMAT=json
USER seesay
VOLUME /data
EXPOSE 8080
HEALTHCHECK --interval=30s --timeout=3s CMD curl -fsS http://127.0.0.1:8080/healthz || exit 1
# SIGTERM lets running runs finish within --shutdown-grace; the rest resume at the next start.
STOPSIGNAL SIGTERM
ENTRYPOINT ["seesay"]
CMD ["serve"]
