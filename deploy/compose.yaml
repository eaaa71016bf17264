# The service as a Zenoh client of a router, on one Docker host. Both containers run the same
# image: the router is the service's own binary in its router role (`tracker router`), so
# there is one build and one Zenoh version (deploy/README.md, "Which router").
#
#   docker compose -f deploy/compose.yaml up --build -d      (from the repository root)
#
# Relative paths below are relative to this folder. Mutual TLS between the two: add
# -f deploy/compose.tls.yaml (deploy/README.md, "TLS").
name: uncertainty-tracker

x-image: &image
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  image: uncertainty-tracker:latest

services:
  # The service name is the host name the configs dial (tcp/zenohd:7447). A stock zenohd can
  # take its place: image eclipse/zenoh:1.10.2, command ["-c", "/etc/zenoh/zenohd.json5"],
  # with ./zenoh/zenohd.json5 mounted there.
  zenohd:
    <<: *image
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    ports:
      # Detectors and consumers on the host or the network connect here (tcp/<host>:7447).
      # Clashes with an onboard service already listening on the host's 127.0.0.1:7447.
      - "7447:7447"
    environment:
      RUST_LOG: info
    # No HTTP in the router role: the image's check (GET /readyz) does not apply.
    healthcheck:
      disable: true
    # The router writes no file and needs no capability (7447 is unprivileged).
    user: "10001:10001"
    read_only: true
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    # SIGTERM: the router closes its Zenoh session and exits 0.
    stop_grace_period: 5s
    restart: unless-stopped

  tracker:
    <<: *image
    command: ["serve", "--config", "/etc/tracker/service.toml"]
    volumes:
      # The same file is baked into the image; mounted so that an edit needs no rebuild.
      - ./config/service-container.toml:/etc/tracker/service.toml:ro
      # Session snapshots ([state] dir): sessions survive restarts and re-creations of the
      # container. A new named volume takes the image directory's owner (uid 10001).
      - tracker-state:/var/lib/tracker/state
    depends_on:
      # Started, not ready: the router has no health check. The service retries the
      # connection for 30 s (zenoh/client.json5), then exits and is restarted.
      zenohd:
        condition: service_started
    ports:
      # All host interfaces; "127.0.0.1:8080:8080" keeps the API on the host only.
      - "8080:8080"
    environment:
      RUST_LOG: info
    user: "10001:10001"
    read_only: true
    tmpfs:
      - /tmp
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    healthcheck:
      # GET http://127.0.0.1:8080/readyz inside the container; exit 0 on 200.
      test: ["CMD", "tracker", "healthcheck"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 20s
    # SIGTERM: readiness false, drain, exit 0; SIGKILL after this long.
    stop_grace_period: 15s
    restart: unless-stopped

volumes:
  tracker-state:
