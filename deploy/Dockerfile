# syntax=docker/dockerfile:1
# Multi-stage build of sdpgd-server (and the sdpgd client, for the load-client service).
# Build from the repository root:  docker build -f deploy/Dockerfile -t sdpgd .

ARG RUST_VERSION=1.95
FROM rust:${RUST_VERSION}-bookworm AS chef
RUN apt-get update && apt-get install -y --no-install-recommends libopenblas-dev \
    && rm -rf /var/lib/apt/lists/*
RUN cargo install cargo-chef --locked
WORKDIR /src

# 1. The dependency recipe: changes only when Cargo.toml / Cargo.lock change.
FROM chef AS planner
COPY . .
RUN cargo chef prepare --recipe-path recipe.json

# 2. Dependencies, cached in their own layer.
FROM chef AS builder
COPY --from=planner /src/recipe.json recipe.json
RUN cargo chef cook --release --recipe-path recipe.json
# 3. The workspace itself.
COPY . .
RUN cargo build --release --locked -p sdpgd-server -p sdpgd-client \
    && strip target/release/sdpgd-server target/release/sdpgd

# 4. Small runtime image: the OpenBLAS runtime only, a non-root user.
FROM debian:bookworm-slim AS runtime
RUN apt-get update && apt-get install -y --no-install-recommends libopenblas0-pthread curl ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --home-dir /var/lib/sdpgd --create-home sdpgd
COPY --from=builder /src/target/release/sdpgd-server /usr/local/bin/sdpgd-server
COPY --from=builder /src/target/release/sdpgd /usr/local/bin/sdpgd
USER 10001:10001
WORKDIR /var/lib/sdpgd
ENV SDPGD_HTTP_ADDR=0.0.0.0:8080 \
    SDPGD_GRPC_ADDR=0.0.0.0:50051 \
    SDPGD_DATA_DIR=/var/lib/sdpgd/data \
    OPENBLAS_NUM_THREADS=1 \
    RUST_LOG=info
EXPOSE 8080 50051
VOLUME ["/var/lib/sdpgd/data"]
HEALTHCHECK --interval=10s --timeout=3s --start-period=10s --retries=3 \
    CMD curl -fsS http://127.0.0.1:8080/healthz || exit 1
# Exec form: the server is PID 1 and receives SIGTERM itself; it stops accepting, lets running
# jobs finish within SDPGD_SHUTDOWN_GRACE_S and re-queues the rest.
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/sdpgd-server"]
CMD ["serve"]
