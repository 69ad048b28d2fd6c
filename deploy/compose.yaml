# coop-rl on Docker Compose: a router, the replay server, the learner and N actors, one container each, all
# clients of the router (--mode client: every message goes through it, which is what lets the router's access
# control see everything, and what lets actors on another machine join without reaching the other containers'
# private addresses).
#
# Authenticated by default: first make the run's credentials (deploy/README.md, "Authentication"), one directory
# per role, of which each service mounts its own only (at /run/secrets/coop-rl):
#   coop credentials --run-id push1 --out deploy/credentials --mount /run/secrets/coop-rl --router-host router --router-host 10.0.0.5
#   docker compose -f deploy/compose.yaml build
#   COOP_RUN_ID=push1 docker compose -f deploy/compose.yaml up --scale actor=4
# The container user is uid 1000 and the files are owner-only: `chown -R 1000 deploy/credentials` where you are
# not uid 1000. An open run (no credentials; anyone who reaches the port may join), said so:
#   COOP_RUN_ID=push1 docker compose -f deploy/compose.yaml -f deploy/compose.open.yaml up --scale actor=4
#
# Two machines (deploy/README.md walks through it): on machine A (10.0.0.5) `up router replay learner` (the router
# publishes port 7447 on A); copy deploy/credentials/actor/ (that directory only) to machine B, and there
#   COOP_RUN_ID=push1 COOP_ENDPOINT=tcp/10.0.0.5:7447 docker compose -f deploy/compose.yaml up --no-deps --scale actor=8 actor
#
# Settings (environment of the `docker compose` command; defaults after :-):
#   COOP_RUN_ID      run id, namespaces every key (the credentials' --run-id: the router admits that run only); the
#                    run directory is /runs/$COOP_RUN_ID in the volume `runs`
#   COOP_CONFIG      recipe, a path inside the image (deploy/*.toml) or one you mount
#   COOP_CREDENTIALS the `coop credentials --out` directory (relative to deploy/): each service mounts ROLE/ of it
#   COOP_ENDPOINT    where the components reach the router: tcp/router:7447 on this machine's compose network
#   COOP_LISTEN      where the router listens
#   COOP_PORT        the port published on this machine for other machines' components
#                    Mutual TLS: credentials made with --tls, then COOP_LISTEN=tls/0.0.0.0:7447 and
#                    COOP_ENDPOINT=tls/router:7447 (on B tls/10.0.0.5:7447; every name there in --router-host)
#   COOP_DEVICE      learner device: auto, cpu or cuda (GPU: add -f deploy/compose.gpu.yaml)
#   COOP_IMAGE       the CPU image (built from deploy/docker/Dockerfile)
#
# Actors take no --actor-id: `coop actor` without one picks an id of its own, unique in the run, from its Zenoh
# session (the multi-machine work of issue 15), so `--scale actor=N` on any number of machines needs no
# bookkeeping. Shared memory is off (--no-shared-memory): containers do not share /dev/shm.
#
# When the learner reaches the budget it stops the run: the replay server and the actors exit 0 and stay down
# (restart: on-failure); the router stays up for the next run. A learner that crashes is restarted and resumes
# from its checkpoint (deploy/learner.sh); the replay server restarts from its snapshot in the same volume.

name: coop-rl  # the project: containers coop-rl-learner-1, ..., the volume coop-rl_runs

x-coop: &coop
  image: ${COOP_IMAGE:-coop-rl:cpu}
  build:
    context: ..
    dockerfile: deploy/docker/Dockerfile
  init: true
  restart: on-failure
  stop_grace_period: 60s
  environment:
    OMP_NUM_THREADS: "1"

services:
  router:
    <<: *coop
    restart: unless-stopped
    command:
      - router
      - --listen
      - ${COOP_LISTEN:-tcp/0.0.0.0:7447}
      - --no-shared-memory
      - --zenoh-config
      - /run/secrets/coop-rl/router.json5
    ports:
      - ${COOP_PORT:-7447}:7447
    volumes:
      - ${COOP_CREDENTIALS:-./credentials}/router:/run/secrets/coop-rl:ro

  replay:
    <<: *coop
    depends_on: [router]
    command:
      - replay
      - --config
      - ${COOP_CONFIG:-deploy/fetch_push.toml}
      - --run-id
      - ${COOP_RUN_ID:-run1}
      - --run-dir
      - /runs/${COOP_RUN_ID:-run1}
      - --mode
      - client
      - --connect
      - ${COOP_ENDPOINT:-tcp/router:7447}
      - --no-shared-memory
      - --zenoh-config
      - /run/secrets/coop-rl/replay.json5
    volumes:
      - runs:/runs
      - ${COOP_CREDENTIALS:-./credentials}/replay:/run/secrets/coop-rl:ro

  learner:
    <<: *coop
    depends_on: [router]
    entrypoint: ["/opt/coop-rl/deploy/learner.sh"]
    command:
      - /runs/${COOP_RUN_ID:-run1}
      - --config
      - ${COOP_CONFIG:-deploy/fetch_push.toml}
      - --run-id
      - ${COOP_RUN_ID:-run1}
      - --mode
      - client
      - --connect
      - ${COOP_ENDPOINT:-tcp/router:7447}
      - --device
      - ${COOP_DEVICE:-auto}
      - --no-shared-memory
      - --zenoh-config
      - /run/secrets/coop-rl/learner.json5
    volumes:
      - runs:/runs
      - ${COOP_CREDENTIALS:-./credentials}/learner:/run/secrets/coop-rl:ro

  actor:
    <<: *coop
    depends_on: [router]
    command:
      - actor
      - --config
      - ${COOP_CONFIG:-deploy/fetch_push.toml}
      - --run-id
      - ${COOP_RUN_ID:-run1}
      - --mode
      - client
      - --connect
      - ${COOP_ENDPOINT:-tcp/router:7447}
      - --no-shared-memory
      - --zenoh-config
      - /run/secrets/coop-rl/actor.json5
    volumes:
      - ${COOP_CREDENTIALS:-./credentials}/actor:/run/secrets/coop-rl:ro

volumes:
  runs:
