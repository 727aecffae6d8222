# Swap the default router (`nsres router`) for the official zenohd, with its REST plugin:
#
#   docker-compose -f compose.yaml -f deploy/zenohd/compose.zenohd.yaml up -d --scale worker=16
#   curl http://127.0.0.1:8000/@/*/router          # admin space: sessions and links
#
# The eclipse/zenoh image's entrypoint runs `zenohd "$@"`, so `command:` is zenohd's flags.
# Its healthcheck asks the REST plugin (busybox wget is in the image) for the router's admin
# space.  Only the router changes; every nsres service still connects to tcp/router:7447.
version: "2.4"

services:
  router:
    image: ${NSRES_ZENOHD_IMAGE:-nsres-zenohd:1.10.2}
    build:
      context: deploy/zenohd
      args:
        ZENOHD_IMAGE: ${ZENOHD_IMAGE:-eclipse/zenoh:1.10.2}
    command: ["--config", "/etc/zenohd/zenohd.json5", "--rest-http-port", "8000"]
    environment:
      RUST_LOG: ${RUST_LOG:-info}
    ports:
      - "${NSRES_ROUTER_BIND:-127.0.0.1}:${NSRES_REST_PORT:-8000}:8000"
    healthcheck:
      test: ["CMD-SHELL", "wget -q -O /dev/null 'http://127.0.0.1:8000/@/*/router' || exit 1"]
      interval: 5s
      timeout: 10s
      retries: 3
      start_period: 10s
