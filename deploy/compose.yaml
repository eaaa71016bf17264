# The service as a Zenoh client of a zenohd router, on one Docker host.
#
#   docker compose -f deploy/compose.yaml up --build -d      (from the repository root)
#
# Relative paths below are relative to this folder. Mutual TLS between the two: add
# -f deploy/compose.tls.yaml (deploy/README.md, "TLS").
name: uncertainty-tracker

services:
  zenohd:
    image: eclipse/zenoh:1.10.2
    # The image's entrypoint passes these arguments on to zenohd.
    command: ["-c", "/etc/zenoh/zenohd.json5"]
    volumes:
      - ./zenoh/zenohd.json5:/etc/zenoh/zenohd.json5:ro
    ports:
      # Detectors and consumers on the host or the network connect here (tcp/<host>:7447).
      # Clashes with an onboard service already listening on the host's 127.0.0.1:7447.
      - "7447:7447"
    environment:
      RUST_LOG: info
    # zenohd would be PID 1 and ignore SIGTERM; the init process forwards it.
    init: true
    # zenohd needs no root: port 7447 is unprivileged and it writes no file.
    user: "10001:10001"
    read_only: true
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    restart: unless-stopped

  tracker:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: uncertainty-tracker:latest
    command: ["serve", "--config", "/etc/tracker/service.toml"]
    volumes:
      # The same file is baked into the image; mounted so that an edit needs no rebuild.
      - ./config/service-container.toml:/etc/tracker/service.toml:ro
    depends_on:
      # Started, not ready: the image has no probe for zenohd. The service retries the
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
