# The learner on an NVIDIA GPU: an override of compose.yaml (the CUDA image, one GPU reserved; needs the NVIDIA
# Container Toolkit on the host).
#
#   COOP_RUN_ID=push1 COOP_DEVICE=cuda docker compose -f deploy/compose.yaml -f deploy/compose.gpu.yaml up router replay learner
#
# COOP_DEVICE=cuda makes a learner that cannot see the GPU fail at start instead of training on the CPU (the
# default, auto, takes cuda when torch sees one).
services:
  learner:
    image: ${COOP_CUDA_IMAGE:-coop-rl:cuda}
    build:
      context: ..
      dockerfile: deploy/docker/Dockerfile.cuda
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
