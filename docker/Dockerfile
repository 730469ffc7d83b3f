# mcrl CPU image (mcrl:cpu): ingest, sql and serve, and train/embed/eval on the CPU.
#
#   make images                  # scripts/images.sh: the local base, then this and the others
#   docker run --rm --network host -v "$PWD/store:/data/store" mcrl:cpu \
#     serve --store /data/store --addr 127.0.0.1:8080
#
# No compiler runs here: the build context is the folder scripts/images.sh assembles from
# cargo's binaries, bin/ (`mcrl`, and `mcrl-train`, which mcrl execs for serve, train, embed,
# eval) and torch/ (the libtorch libraries mcrl-train loads, in the wheel's layout: torch/lib
# beside nvidia/, where torch's RPATH looks). BASE is any Debian-like image: `make images`
# passes one made by mmdebstrap from Debian's mirror; where a registry is reachable the
# default works unchanged.
ARG BASE=debian:bookworm-slim
FROM ${BASE}
# The local base has curl and the CA certificates already; a slim image from a registry gets
# them here (curl runs the health check, the certificates verify S3 endpoints).
RUN if ! command -v curl >/dev/null; then \
        apt-get update \
        && apt-get install -y --no-install-recommends ca-certificates curl \
        && rm -rf /var/lib/apt/lists/*; \
    fi \
    && useradd --system --uid 10001 --user-group --home-dir /home/mcrl --create-home mcrl \
    && mkdir -p /data/store /logs /var/cache/mcrl \
    && chown -R mcrl:mcrl /data /logs /var/cache/mcrl
COPY torch/ /opt/torch/
COPY bin/mcrl bin/mcrl-train /usr/local/bin/
# Work folders of s3:// stores (the pulled copy that serve reads, ingest's work files).
ENV LD_LIBRARY_PATH=/opt/torch/torch/lib \
    MCRL_CACHE_DIR=/var/cache/mcrl \
    RUST_LOG=info
USER 10001:10001
WORKDIR /home/mcrl
EXPOSE 8080
HEALTHCHECK --interval=15s --timeout=3s --start-period=30s --retries=3 \
    CMD ["curl", "-fsS", "-o", "/dev/null", "http://127.0.0.1:8080/healthz"]
ENTRYPOINT ["mcrl"]
# 0.0.0.0 for `docker run -p` and Kubernetes; with --network host pass --addr 127.0.0.1:PORT.
CMD ["serve", "--store", "/data/store", "--addr", "0.0.0.0:8080"]
