# syntax=docker/dockerfile:1
# mcrl CPU image: ingest, sql, serve (no libtorch; train/embed/eval live in Dockerfile.trainer).
#
#   docker build -f docker/Dockerfile -t mcrl:cpu .
#   docker run --rm -p 8080:8080 -v "$PWD/store:/data/store" mcrl:cpu
#
# Build context is the repository root; docker/Dockerfile.dockerignore keeps target/ and the
# venv out of it.

FROM rust:1.95-bookworm AS builder
# Extra cargo features of mcrl: `--build-arg FEATURES=ballista` adds `mcrl cluster` and
# `mcrl sql --cluster` (Apache DataFusion Ballista). The `full` profile: SQL over large stores
# runs several times faster than in `release`, which builds faster (Cargo.toml).
ARG FEATURES=""
# CMake and NASM build libjpeg-turbo, ingest's JPEG codec (turbojpeg-sys, with its SIMD code).
RUN apt-get update \
    && apt-get install -y --no-install-recommends cmake nasm \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --profile full --locked -p mcrl --bin mcrl --features "${FEATURES}" \
    && install -D -m 0755 target/full/mcrl /out/mcrl

FROM debian:bookworm-slim AS runtime
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates curl \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --user-group --home-dir /home/mcrl --create-home mcrl \
    && mkdir -p /data/store /logs /var/cache/mcrl \
    && chown -R mcrl:mcrl /data /logs /var/cache/mcrl
COPY --from=builder /out/mcrl /usr/local/bin/mcrl
# Work folders of s3:// stores (the pulled copy that serve reads, ingest's work files).
ENV MCRL_CACHE_DIR=/var/cache/mcrl \
    RUST_LOG=info
USER 10001:10001
WORKDIR /home/mcrl
EXPOSE 8080
HEALTHCHECK --interval=15s --timeout=3s --start-period=30s --retries=3 \
    CMD ["sh", "-c", "curl -fsS http://127.0.0.1:8080/healthz || exit 1"]
ENTRYPOINT ["mcrl"]
CMD ["serve", "--store", "/data/store", "--addr", "0.0.0.0:8080"]
