# syntax=docker/dockerfile:1
#
# The tracking service (`tracker serve`, and `tracker router` for a Zenoh router) in a slim glibc
# image, run as a non-root user. One recipe, two ways to fill it (deploy/README.md, "Container
# image"):
#
# - With a registry (Docker, BuildKit, the default builder since Docker 23): everything is built
#   here, from the repository root:
#
#     docker build -f deploy/Dockerfile -t uncertainty-tracker .
#
#   A root .dockerignore excluding target/ keeps the build context small.
#
# - Without a registry (deploy/test-containers.sh, podman/buildah): a base made from Debian's
#   packages with debootstrap, and the binary and ONNX Runtime library built on the host:
#
#     podman build --isolation=chroot --format docker -f deploy/Dockerfile \
#         --build-arg BASE=localhost/tracker-base:bookworm --build-arg ARTIFACTS=prebuilt \
#         -t uncertainty-tracker CONTEXT
#
#   where CONTEXT has the repository's configs/, models/occupancy/, deploy/config/ and
#   deploy/zenoh/, plus deploy/prebuilt/tracker and deploy/prebuilt/libonnxruntime.so.1.31.1.
#   Only the stages the runtime needs are built, so neither the python nor the rust image is
#   pulled. The runtime stage is the same text in both cases.

# Toolchain of the build stage (the crate needs >= 1.85). ORT_VERSION names the ONNX Runtime
# library the binary loads through ORT_DYLIB_PATH; it is the version scripts/setup_onnxruntime.sh
# fetches, so change both together.
ARG RUST_VERSION=1.95
ARG ORT_VERSION=1.31.1
# Runtime base: any Debian bookworm (glibc 2.36, libstdc++6, useradd). Without a registry:
# localhost/tracker-base:bookworm (debootstrap --variant=minbase, deploy/test-containers.sh).
ARG BASE=debian:bookworm-slim
# Where the binary and the library come from: "compiled" (the ort and build stages below) or
# "prebuilt" (deploy/prebuilt/ of the build context).
ARG ARTIFACTS=compiled

# ---------------------------------------------------------------------------------------------
# ONNX Runtime: libonnxruntime.so from the PyPI wheel (a zip file), fetched by the repository's
# own script. A stage of its own, so that it is cached apart from the Rust build and runs beside
# it. The wheel is manylinux_2_28: glibc >= 2.28, which bookworm (2.36) has. pip picks the wheel
# of the build platform (x86_64 or aarch64).
FROM python:3.11-slim-bookworm AS ort
ARG ORT_VERSION
COPY scripts/setup_onnxruntime.sh /tmp/setup_onnxruntime.sh
RUN set -eux; \
    TRACKER_ORT_DIR=/out bash /tmp/setup_onnxruntime.sh; \
    test -f "/out/libonnxruntime.so.${ORT_VERSION}"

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
# The two sources of /out/tracker and /out/libonnxruntime.so.<version>; ARTIFACTS picks one,
# and only that one's stages are built.
FROM scratch AS compiled
COPY --from=ort /out/ /out/
COPY --from=build /out/ /out/

FROM scratch AS prebuilt
COPY deploy/prebuilt/ /out/

FROM ${ARTIFACTS} AS artifacts

# ---------------------------------------------------------------------------------------------
# Runtime: the same steps on either base. Nothing here needs the network when the base already
# has ca-certificates (the debootstrap base does); on debian:bookworm-slim, apt fetches it.
FROM ${BASE} AS runtime
ARG ORT_VERSION
LABEL org.opencontainers.image.title="uncertainty-tracker" \
      org.opencontainers.image.description="Multi-object tracking service (tracker serve) and Zenoh router (tracker router)" \
      org.opencontainers.image.licenses="MIT OR Apache-2.0"
# ca-certificates for TLS to hosts with public certificates. libstdc++6 (libonnxruntime.so links
# against it) is in every Debian base: apt itself needs it. /var/lib/tracker/state is the
# service's state directory (session snapshots): a volume goes there, and a new named volume
# takes this directory's owner, uid 10001.
RUN set -eux; \
    if [ ! -e /etc/ssl/certs/ca-certificates.crt ]; then \
        apt-get update; \
        apt-get install -y --no-install-recommends ca-certificates; \
        rm -rf /var/lib/apt/lists/*; \
    fi; \
    ldconfig -p | grep -q "libstdc++\.so\.6 "; \
    groupadd --system --gid 10001 tracker; \
    useradd --system --uid 10001 --gid tracker --no-create-home --home-dir /nonexistent \
        --shell /usr/sbin/nologin tracker; \
    mkdir -p /etc/tracker/tls /var/lib/tracker/state; \
    chown -R 10001:10001 /var/lib/tracker

COPY --from=artifacts /out/libonnxruntime.so.${ORT_VERSION} /opt/onnxruntime/lib/
COPY --from=artifacts /out/tracker /usr/local/bin/tracker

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

# 8080: HTTP (/healthz, /readyz, /metrics, /v1/...). 7447: Zenoh, used by `tracker router` and
# by a service whose config makes it listen (peer mode on 0.0.0.0); the shipped container
# config is a client and listens on nothing.
EXPOSE 8080 7447

# `tracker healthcheck` asks http://127.0.0.1:8080/readyz and exits 0 on 200 (no curl here).
# A container running `tracker router` has no HTTP: turn the check off for it
# (compose: healthcheck: disable: true; podman/docker run: --no-healthcheck).
# podman keeps a HEALTHCHECK only in the docker image format (build with --format docker).
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 \
    CMD ["tracker", "healthcheck"]

# SIGTERM (docker stop): readiness false, drain, exit 0.
STOPSIGNAL SIGTERM
ENTRYPOINT ["tracker"]
CMD ["serve", "--config", "/etc/tracker/service.toml"]
