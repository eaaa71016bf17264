# syntax=docker/dockerfile:1
#
# The tracking service (`tracker serve`) in a slim glibc image, run as a non-root user.
# Build from the repository root (BuildKit, the default builder since Docker 23, is needed for
# the cache mounts):
#
#   docker build -f deploy/Dockerfile -t uncertainty-tracker .
#
# A root .dockerignore excluding target/ keeps the build context small (deploy/README.md).

# Toolchain of the build stage (the crate needs >= 1.85) and the ONNX Runtime release whose
# shared library the binary loads through ORT_DYLIB_PATH.
ARG RUST_VERSION=1.95
ARG ORT_VERSION=1.31.1

# ---------------------------------------------------------------------------------------------
# ONNX Runtime: libonnxruntime.so from the PyPI wheel (a zip file). A stage of its own, so that
# it is cached apart from the Rust build and runs beside it. The wheel is manylinux_2_28:
# glibc >= 2.28, which bookworm (2.36) has. pip picks the wheel of the build platform
# (x86_64 or aarch64).
FROM python:3.11-slim-bookworm AS ort
ARG ORT_VERSION
RUN set -eux; \
    pip download --no-cache-dir --disable-pip-version-check "onnxruntime==${ORT_VERSION}" \
        --no-deps --only-binary=:all: -d /tmp/ort; \
    python -c 'import sys, zipfile; zipfile.ZipFile(sys.argv[1]).extract(sys.argv[2], "/tmp/ort/x")' \
        /tmp/ort/onnxruntime-*.whl "onnxruntime/capi/libonnxruntime.so.${ORT_VERSION}"; \
    install -D -m 0644 "/tmp/ort/x/onnxruntime/capi/libonnxruntime.so.${ORT_VERSION}" \
        "/out/libonnxruntime.so.${ORT_VERSION}"

# ---------------------------------------------------------------------------------------------
# Build. Bookworm, like the runtime stage, so the binary needs no newer glibc than it finds.
FROM rust:${RUST_VERSION}-bookworm AS build
ARG TARGETARCH
WORKDIR /src
# Only what `cargo build` reads. Cargo.toml declares [[bench]] targets, so benches/ must be
# there even to build the binary; tests/ too (auto-discovered targets). protox compiles
# proto/ in build.rs: no system protoc.
COPY Cargo.toml Cargo.lock build.rs ./
COPY proto/ proto/
COPY src/ src/
COPY benches/ benches/
COPY tests/ tests/
# Cache mounts keep the crates.io downloads and target/ (compiled dependencies) between builds.
# target/ is a cache, not part of the image, so the binary is copied out of it before the step
# ends. One target cache per architecture. The sources get a fresh mtime: cargo decides what
# to rebuild by mtime, and a file restored with an older one than the cached build would be
# skipped.
RUN --mount=type=cache,target=/usr/local/cargo/registry,sharing=locked \
    --mount=type=cache,target=/usr/local/cargo/git,sharing=locked \
    --mount=type=cache,id=uncertainty-tracker-target-${TARGETARCH},target=/src/target,sharing=locked \
    set -eux; \
    find build.rs src proto -type f -exec touch {} +; \
    cargo build --release --locked --bin tracker; \
    install -D -m 0755 target/release/tracker /out/tracker

# ---------------------------------------------------------------------------------------------
# Runtime.
FROM debian:bookworm-slim AS runtime
ARG ORT_VERSION
LABEL org.opencontainers.image.title="uncertainty-tracker" \
      org.opencontainers.image.description="Multi-object tracking service (tracker serve): Zenoh and HTTP" \
      org.opencontainers.image.licenses="MIT OR Apache-2.0"
# ca-certificates for TLS to hosts with public certificates. libstdc++6 is already in the
# slim base (apt needs it); named here because libonnxruntime.so links against it.
RUN set -eux; \
    apt-get update; \
    apt-get install -y --no-install-recommends ca-certificates libstdc++6; \
    rm -rf /var/lib/apt/lists/*; \
    groupadd --system --gid 10001 tracker; \
    useradd --system --uid 10001 --gid tracker --no-create-home --home-dir /nonexistent \
        --shell /usr/sbin/nologin tracker; \
    mkdir -p /etc/tracker/tls

COPY --from=ort /out/ /opt/onnxruntime/lib/
COPY --from=build /out/tracker /usr/local/bin/tracker

# /etc/tracker/: the repository's tracker settings (kitti_pointrcnn.toml, occupancy.toml,
# calibration/) for sessions.tracker_config; service.toml is then replaced by the container
# service config (HTTP on 0.0.0.0:8080, Zenoh client of tcp/zenohd:7447), and the Zenoh
# JSON5 files go to /etc/tracker/zenoh/ (the service config names them relative to itself).
# /etc/tracker/tls/ is the mount point for certificates (deploy/README.md, "TLS").
COPY configs/ /etc/tracker/
# The shipped ONNX models (small, committed; see models/*/MODEL_CARD.md).
COPY models/occupancy/ /usr/share/tracker/models/occupancy/
COPY deploy/config/service-container.toml /etc/tracker/service.toml
COPY deploy/zenoh/client.json5 deploy/zenoh/tls-client.json5 deploy/zenoh/peer.json5 /etc/tracker/zenoh/

# MALLOC_ARENA_MAX=2: with glibc's default (8 arenas a core) the blocking pool's threads
# fragment the heap; measured with `tracker load` (64 sessions × 30 fps, 180 s) the resident
# memory then creeps (+17 MiB from 45 s to 180 s) where with 2 arenas it stays flat (+2 MiB).
ENV ORT_DYLIB_PATH=/opt/onnxruntime/lib/libonnxruntime.so.${ORT_VERSION} \
    MALLOC_ARENA_MAX=2 \
    TRACKER_MODELS=/usr/share/tracker/models \
    RUST_LOG=info

# Numeric, so that orchestrators can check "not root" without reading /etc/passwd.
USER 10001:10001

# 8080: HTTP (/healthz, /readyz, /metrics, /v1/...). 7447: Zenoh, only used when the service
# config makes the service listen (peer mode on 0.0.0.0); the shipped container config is a
# client and listens on nothing.
EXPOSE 8080 7447

# `tracker healthcheck` asks http://127.0.0.1:8080/readyz and exits 0 on 200 (no curl here).
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 \
    CMD ["tracker", "healthcheck"]

# SIGTERM (docker stop): readiness false, drain, exit 0.
STOPSIGNAL SIGTERM
ENTRYPOINT ["tracker"]
CMD ["serve", "--config", "/etc/tracker/service.toml"]
