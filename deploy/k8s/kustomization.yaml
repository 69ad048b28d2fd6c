# coop-rl on Kubernetes: a router (Deployment + Service coop-router:7447), the replay server, the learner and the
# actors (Deployments), the recipe (ConfigMap coop-recipe), the run id (ConfigMap coop-run) and the run directory
# (PersistentVolumeClaims), and NetworkPolicies (networkpolicy.yaml: only the router accepts connections, only from the
# run's pods; the others reach only the router and DNS).
#
#   kubectl apply -k deploy/k8s                        # `kubectl kustomize deploy/k8s` shows what it applies
#   kubectl scale deployment/coop-actor --replicas=16   # the actor count
#
# The learner on a GPU (gpu/: nvidia.com/gpu) and mutual TLS with access control (tls/) are components: uncomment
# them at the end.
#
# Images: build deploy/docker/Dockerfile (coop-rl:cpu) and Dockerfile.cuda (coop-rl:cuda), push them to a registry
# your nodes pull from, and give that name here (images:, below: newName only, so that both tags keep theirs).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: coop-rl
resources:
  - configmap.yaml
  - pvc.yaml
  - router.yaml
  - replay.yaml
  - learner.yaml
  - actor.yaml
  - networkpolicy.yaml
# images:
#   - name: coop-rl
#     newName: registry.example.com/coop-rl
# components:
#   - gpu
#   - tls
