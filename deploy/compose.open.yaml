# An open run (no credentials: anyone who reaches the router's port may join it), an override of compose.yaml
# for a network you trust, asked for by name: the same command lines without --zenoh-config, and the router's
# --open-run (without it, `coop router` refuses to listen beyond loopback unauthenticated).
#
#   COOP_RUN_ID=push1 docker compose -f deploy/compose.yaml -f deploy/compose.open.yaml up --scale actor=4
#
# The base's credentials mounts stay (Docker creates their directories, empty, where deploy/credentials/ is missing);
# nothing reads them. tests/unit/test_deploy.py keeps these commands equal to compose.yaml's less their credentials.
services:
  router:
    command:
      - router
      - --listen
      - ${COOP_LISTEN:-tcp/0.0.0.0:7447}
      - --no-shared-memory
      - --open-run
  replay:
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
  learner:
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
  actor:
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
