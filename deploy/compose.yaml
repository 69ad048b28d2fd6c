# coop-rl on Docker Compose: a router, the replay server, the learner and N actors, one container each, all
# clients of the router (--mode client: every message goes through it, which is what lets the router's access
# control see everything once TLS is on, and what lets actors on another machine join without reaching the other
# containers' private addresses).
#
#   docker compose -f deploy/compose.yaml build
#   COOP_RUN_ID=push1 docker compose -f deploy/compose.yaml up --scale actor=4
#
# Two machines (deploy/README.md walks through it): on machine A (10.0.0.5) `up router replay learner` (the router
# publishes port 7447 on A); on machine B
#   COOP_RUN_ID=push1 COOP_ENDPOINT=tcp/10.0.0.5:7447 docker compose -f deploy/compose.yaml up --no-deps --scale actor=8 actor
#
# Settings (environment of the `docker compose` command; defaults after :-):
#   COOP_RUN_ID     run id, namespaces every key; the run directory is /runs/$COOP_RUN_ID in the volume `runs`
#   COOP_CONFIG     recipe, a path inside the image (deploy/*.toml) or one you mount
#   COOP_ENDPOINT   where the components reach the router: tcp/router:7447 on this machine's compose network
#   COOP_LISTEN     where the router listens
#   COOP_PORT       the port published on this machine for other machines' components
#   COOP_TLS        set (e.g. 1) to give every component its role's Zenoh configuration deploy/zenoh/ROLE.json5
#                   (mutual TLS, access control at the router); then also COOP_LISTEN=tls/0.0.0.0:7447 and
#                   COOP_ENDPOINT=tls/router:7447 (or tls/10.0.0.5:7447), and certificates in deploy/certs
#                   whose SAN names that host (deploy/README.md, "Authentication")
#   COOP_ROUTER_OPEN  --open-run (the default: plain TCP, anyone who reaches the port may join; the router refuses
#                   to listen beyond loopback without authentication unless told so); with COOP_TLS set it to
#                   --no-open-run
#   COOP_DEVICE     learner device: auto, cpu or cuda (GPU: add -f deploy/compose.gpu.yaml)
#   COOP_IMAGE      the CPU image (built from deploy/docker/Dockerfile)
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
  volumes:
    # deploy/certs, read by deploy/zenoh/ROLE.json5 when COOP_TLS is set (Docker creates it empty where it is missing)
    - ./certs:/opt/coop-rl/deploy/certs:ro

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
      - ${COOP_TLS:+deploy/zenoh/router.json5}
      - ${COOP_ROUTER_OPEN:---open-run}
    ports:
      - ${COOP_PORT:-7447}:7447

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
      - ${COOP_TLS:+deploy/zenoh/replay.json5}
    volumes:
      - runs:/runs
      - ./certs:/opt/coop-rl/deploy/certs:ro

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
      - ${COOP_TLS:+deploy/zenoh/learner.json5}
    volumes:
      - runs:/runs
      - ./certs:/opt/coop-rl/deploy/certs:ro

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
      - ${COOP_TLS:+deploy/zenoh/actor.json5}

volumes:
  runs:
