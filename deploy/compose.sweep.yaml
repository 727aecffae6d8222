# A sweep on one pool: the `sweep` service runs every run's archive and master (one archive
# per run, in the runs volume), NSRES_SWEEP_PARALLEL runs at once, and the following
# workers of compose.yaml serve them all, each run with pending tasks an equal share of
# every worker (docs/deploy.md, "A sweep on one pool"):
#
#   NSRES_WORKER_FOLLOW=true NSRES_PRESET=frostbite-lid NSRES_SWEEP_SEEDS=0-4 \
#     docker-compose -f compose.yaml -f deploy/compose.sweep.yaml up -d --scale worker=16 \
#     router worker sweep
#   docker-compose -f compose.yaml -f deploy/compose.sweep.yaml logs -f sweep
#
# Start only router, worker and sweep: the sweep starts the archives and masters itself.
# The sweep exits 0 once every run is done (its summary is runs/<name>-sweep.csv); run the
# same `up` again after an interruption: it skips the finished runs and resumes the others.
version: "2.4"

services:
  sweep:
    image: ${NSRES_IMAGE:-nsres:latest}
    build: .
    init: true
    depends_on:
      router:
        condition: service_healthy
    command: ["sweep"]
    environment:
      NSRES_MODE: client
      NSRES_CONNECT: tcp/router:7447
      NSRES_LOG_LEVEL: ${NSRES_LOG_LEVEL:-info}
      NSRES_LOG_FORMAT: ${NSRES_LOG_FORMAT:-plain}
      RUST_LOG: ${RUST_LOG:-}  # zenoh's own log when set, e.g. error (docs/deploy.md)
      NSRES_PRESET: ${NSRES_PRESET:-quickstart}
      NSRES_OVERRIDES: ${NSRES_OVERRIDES:-}
      NSRES_SEEDS: ${NSRES_SWEEP_SEEDS:-0-4}
      NSRES_NOVELTY: ${NSRES_SWEEP_NOVELTY:-} # e.g. knn,lid; empty: the preset's kind
      NSRES_NAME: ${NSRES_SWEEP_NAME:-} # empty: the preset's name
      NSRES_PARALLEL: ${NSRES_SWEEP_PARALLEL:-2}
      NSRES_OUT_DIR: /app/runs
      NSRES_NOISE_CACHE: /noise # the masters map the workers' noise table file
    volumes:
      - runs:/app/runs # runs/<run-id>/ of every run, with its archive/, and the summary
      - noise:/noise
    restart: "no"
    stop_grace_period: 60s # SIGTERM: every run going stops cleanly, resumable
