# nsres on one Docker host: a zenoh router, the archive, the master and any number of workers.
#
#   docker build -t nsres:latest .          (needs the CPU torch wheel: see Dockerfile)
#   docker-compose up -d --scale worker=16  (or `docker compose ...`)
#   docker-compose logs -f master
#
# Config: the preset is ONE variable, NSRES_PRESET (default quickstart); more fields come
# from NSRES_OVERRIDES (comma-separated section.field=value).  Set them in the shell, in
# ./.env, or in an env file: `docker-compose --env-file deploy/compose.env up ...`.
# docs/deploy.md has the details, the official zenohd router, and lab machines.
#
# Every service is a zenoh CLIENT of the router (tcp/router:7447): never peer mode, in
# which 16 workers would gossip into a full mesh and advertise container addresses.
# Multicast scouting is always off and shared memory is off by default (common/bus/config.py).
#
# Format 2.4 so that docker-compose 1.29 (Debian) and the compose plugin both read it.
version: "2.4"

x-nsres: &nsres
  image: ${NSRES_IMAGE:-nsres:latest}
  build: .
  init: true # tini as PID 1: signals reach nsres, zombies are reaped
  depends_on:
    router:
      condition: service_healthy

# Healthchecks run `python -m services.inspection.health --role ROLE` (the same as `nsres health`, without
# importing every nsres plugin): it opens a short client session to the router and looks for
# the role's liveliness token; see services/health.py.

x-client-env: &client-env
  NSRES_MODE: client
  NSRES_CONNECT: tcp/router:7447
  NSRES_LOG_LEVEL: ${NSRES_LOG_LEVEL:-info}
  NSRES_LOG_FORMAT: ${NSRES_LOG_FORMAT:-plain}
  RUST_LOG: ${RUST_LOG:-}  # zenoh's own log when set, e.g. error (docs/deploy.md)

services:
  router:
    image: ${NSRES_IMAGE:-nsres:latest}
    build: .
    init: true
    # Swap in the official zenohd (REST plugin on 8000): see docs/deploy.md.
    # --listen is required: without it the router listens on loopback only, and the other
    # containers cannot reach it. The compose network is the trust boundary (docs/security.md).
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    environment:
      NSRES_LOG_LEVEL: ${NSRES_LOG_LEVEL:-info}
      NSRES_LOG_FORMAT: ${NSRES_LOG_FORMAT:-plain}
      RUST_LOG: ${RUST_LOG:-}  # zenoh's own log when set, e.g. error (docs/deploy.md)
    ports:
      # Published on loopback by default; NSRES_ROUTER_BIND=0.0.0.0 lets lab machines join
      # (secure the bus first: deploy/security/).
      - "${NSRES_ROUTER_BIND:-127.0.0.1}:${NSRES_ROUTER_PORT:-7447}:7447"
    healthcheck:
      # A client session to tcp/127.0.0.1:7447 inside this container must reach a router.
      test: ["CMD", "python", "-m", "services.inspection.health", "--role", "router"]
      interval: 5s
      timeout: 15s
      retries: 3
      start_period: 20s
    restart: unless-stopped

  # Two archive replicas (docs/deploy.md, "Archive replicas"): copy this service as
  # `archive-2`, with command ["archive", "--data-dir", "/data", "--replica", "2"] and a
  # volume of its own (archive-2-data:/data, declared under volumes:); it keeps its copy in
  # /data/<run-id>/archive-2/, fetches what it lacks from this one at start, and the master
  # then waits for both to acknowledge every add. Its healthcheck cannot tell it from this
  # one (both hold an archive token for the run).
  archive:
    <<: *nsres
    command: ["archive", "--data-dir", "/data"]
    environment:
      <<: *client-env
      NSRES_RUN: ${NSRES_RUN_ID:-} # empty: the run of the newest master on the bus
    volumes:
      - archive-data:/data
    healthcheck:
      # Its liveliness token for the run (or for every run with a live master) is on the bus.
      test: ["CMD", "python", "-m", "services.inspection.health", "--role", "archive"]
      interval: 10s
      timeout: 15s
      retries: 3
      start_period: 60s
    restart: unless-stopped

  master:
    <<: *nsres
    command: ["master"]
    environment:
      <<: *client-env
      NSRES_PRESET: ${NSRES_PRESET:-quickstart}
      NSRES_RUN_ID: ${NSRES_RUN_ID:-} # empty: <preset>-<time>
      NSRES_OVERRIDES: ${NSRES_OVERRIDES:-}
      NSRES_RESUME: ${NSRES_RESUME:-false}
      NSRES_NOISE_CACHE: /noise
    volumes:
      - runs:/app/runs # runs/<run-id>/: config.toml, metrics.csv, checkpoints/
      - noise:/noise # the noise table, one file mapped by the master and every worker
    healthcheck:
      # Its liveliness token for NSRES_RUN_ID (or any run) is on the bus.
      test: ["CMD", "python", "-m", "services.inspection.health", "--role", "master"]
      interval: 10s
      timeout: 15s
      retries: 3
      start_period: 120s # building the spec (env, reference batch) comes first
    # The master exits 0 when the last generation is done; restart it by hand with
    # NSRES_RESUME=true and the same NSRES_RUN_ID to continue from its checkpoint.
    restart: "no"

  worker:
    <<: *nsres
    command: ["worker"]
    environment:
      <<: *client-env
      # empty: the newest run on the bus. Following workers serve every live run, up to
      # NSRES_WORKER_MAX_RUNS at once, and the next ones as they come: start them with
      # NSRES_WORKER_FOLLOW=true and no NSRES_WORKER_RUN (docs/deploy.md, "Run ids").
      NSRES_RUN: ${NSRES_WORKER_RUN:-}
      NSRES_FOLLOW: ${NSRES_WORKER_FOLLOW:-false}
      NSRES_MAX_RUNS: ${NSRES_WORKER_MAX_RUNS:-4}
      NSRES_BATCH: ${NSRES_WORKER_BATCH:-1}
      # The noise table (128 MB at the default size) is one file in this volume, which the
      # master and every worker on the host map: one copy in memory, not one per worker.
      NSRES_NOISE_CACHE: /noise
    volumes:
      - noise:/noise
    healthcheck:
      # This container's worker token is on the bus, or no master is there to join yet.
      test: ["CMD", "python", "-m", "services.inspection.health", "--role", "worker"]
      interval: 30s
      timeout: 15s
      retries: 3
      start_period: 120s
    # Workers leave (exit 0) when the master announces the run is done (following ones stay
    # for the next run); a crash restarts.
    #
    # A sweep on one pool: with NSRES_WORKER_FOLLOW=true every worker serves every live run
    # at once (docs/deploy.md, "A sweep on one pool"). deploy/compose.sweep.yaml adds a
    # `sweep` service that runs NSRES_SWEEP_PARALLEL runs at once, each with its own master
    # and archive, on these workers:
    #   NSRES_WORKER_FOLLOW=true docker-compose -f compose.yaml -f deploy/compose.sweep.yaml \
    #     up -d --scale worker=16 router worker sweep
    restart: on-failure
    stop_grace_period: 30s # SIGTERM: finish the current episode, then leave

volumes:
  runs:
  archive-data:
  noise:
