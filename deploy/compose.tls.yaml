# Override of compose.yaml: Zenoh over mutual TLS between the service and the router.
#
#   docker compose -f deploy/compose.yaml -f deploy/compose.tls.yaml up --build -d
#
# Certificates first (deploy/README.md, "TLS"): deploy/tls/zenohd/ and deploy/tls/tracker/,
# each with ca.pem, cert.pem and key.pem, readable by uid 10001; TLS_DIR=/elsewhere to keep
# them outside the work tree.
services:
  zenohd:
    # The file's certificate paths and TLS-only links; --listen goes on top of the file.
    command: ["router", "--config", "/etc/zenoh/zenohd-tls.json5", "--listen", "tls/0.0.0.0:7447"]
    volumes:
      - ./zenoh/zenohd-tls.json5:/etc/zenoh/zenohd-tls.json5:ro
      - ${TLS_DIR:-./tls}/zenohd:/etc/zenoh/tls:ro

  tracker:
    volumes:
      # Replaces compose.yaml's mount of the same target.
      - ./config/service-container-tls.toml:/etc/tracker/service.toml:ro
      - ${TLS_DIR:-./tls}/tracker:/etc/tracker/tls:ro
