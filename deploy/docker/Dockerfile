# syntax=docker/dockerfile:1
# coop-rl, CPU image: every role (router, replay server, actors, and a learner on CPU). From the repository root:
#
#   docker build -f deploy/docker/Dockerfile -t coop-rl:cpu .
#   docker run --rm coop-rl:cpu actor --help
#
# The install is the README's (`pip install torch==2.13.0 -e ".[dev]"`) with .ci/run's system packages (libosmesa6
# libgl1, MUJOCO_GL=osmesa: off-screen rendering for `coop eval --video`); tests/unit/test_deploy.py keeps the three
# in step. The dev extras cost little and let `docker run --rm --entrypoint python coop-rl:cpu -m pytest -q
# tests/unit` check an image where it will run. Python 3.11 is what the project is developed and tested with.
# Dockerfile.cuda beside this file is the same with a CUDA build of torch, for the learner.
#
# A second, torch-free target for the hosts that step simulators or hold the buffer (README, "Install"; docs/install.md):
#
#   docker build -f deploy/docker/Dockerfile --target actor -t coop-rl:actor .            # Fetch actors, replay, router
#   docker build -f deploy/docker/Dockerfile --target actor --build-arg COOP_EXTRAS=robosuite -t coop-rl:actor .
#
# It is the plain install (`pip install -e .`, or with COOP_EXTRAS the extras named, e.g. robosuite), without torch,
# TensorBoard or the tools: about a tenth of the full install's size (docs/install.md). `coop learner` and `coop eval`
# in it stop with a one-line message naming the missing extra. The last stage (the full image) is the default target.
FROM python:3.11-slim AS base

ENV DEBIAN_FRONTEND=noninteractive \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONUNBUFFERED=1 \
    MUJOCO_GL=osmesa

# Unpinned, as .ci/run installs them: the distribution's current security updates.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends libosmesa6 libgl1 \
    && rm -rf /var/lib/apt/lists/*

# Shared by both targets. The repository goes to WORKDIR (the recipes deploy/*.toml and Zenoh configurations
# deploy/zenoh/*.json5 name paths relative to it, so the image runs from it; .dockerignore keeps runs/, credentials
# and caches out). An unprivileged user (each target switches to it once its installs are done); /runs is where run
# directories go (a volume: compose.yaml, k8s/pvc.yaml; a fresh named volume mounted there starts with this
# ownership), and runs/ points there, so the default run directory runs/<run-id> lands in it too.
RUN useradd --create-home --uid 1000 coop && mkdir -p /runs && chown coop:coop /runs
WORKDIR /opt/coop-rl
RUN ln -s /runs runs
VOLUME ["/runs"]
EXPOSE 7447
ENTRYPOINT ["coop"]
CMD ["--help"]

# ---------------------------------------------------------------------------------------------- actor: torch-free
FROM base AS actor
ARG COOP_EXTRAS=""
COPY . .
RUN pip install -e ".${COOP_EXTRAS:+[$COOP_EXTRAS]}" \
    && coop --help >/dev/null \
    && python -c "import mujoco, zenoh, importlib.util as u; assert u.find_spec('torch') is None"
USER 1000:1000

# ---------------------------------------------------------------------------------------------- full (default)
FROM base AS full
# torch first, in a layer of its own (it changes far less often than the project). Its CPU build: a plain
# `pip install torch` on Linux x86_64 takes the CUDA one (several GB of CUDA libraries no CPU role uses).
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
RUN pip install --index-url "${TORCH_INDEX_URL}" torch==2.13.0 \
    && python -c "import torch; assert torch.version.cuda is None, torch.version.cuda"

COPY . .
RUN pip install -e ".[dev]" \
    && coop --help >/dev/null \
    && python -c "import mujoco, robosuite, zenoh; mujoco.GLContext(64, 64).make_current()"
USER 1000:1000
