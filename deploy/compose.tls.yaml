# Override of compose.yaml: Zenoh over mutual TLS between the service and zenohd.
#
#   docker compose -f deploy/compose.yaml -f deploy/compose.tls.yaml up --build -d
#
# Certificates first (deploy/README.md, "TLS"): deploy/tls/zenohd/ and deploy/tls/tracker/,
# each with ca.pem, cert.pem and key.pem, readable by uid 10001; TLS_DIR=/elsewhere to keep
# them outside the work tree. The service's binary must be built with Zenoh's TLS transport.
services:
  zenohd:
    command: ["-c", "/etc/zenoh/zenohd-tls.json5"]
    volumes:
      - ./zenoh/zenohd-tls.json5:/etc/zenoh/zenohd-tls.json5:ro
      - ${TLS_DIR:-./tls}/zenohd:/etc/zenoh/tls:ro

  tracker:
    volumes:
      # Replaces compose.yaml's mount of the same target.
      - ./config/service-container-tls.toml:/etc/tracker/service.toml:ro
      - ${TLS_DIR:-./tls}/tracker:/etc/tracker/tls:ro
