# The learner on one NVIDIA GPU: the CUDA image (deploy/docker/Dockerfile.cuda), a limit of nvidia.com/gpu: 1 (the
# NVIDIA device plugin schedules it onto a GPU node), a toleration for GPU nodes' usual taint, and --device cuda
# (a pod that cannot see the GPU fails at start instead of training on the CPU). Turn it on in
# ../kustomization.yaml (components:).
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
patches:
  - path: learner-gpu.yaml
