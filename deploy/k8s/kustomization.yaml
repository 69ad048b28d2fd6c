# coop-rl on Kubernetes: a router (Deployment + Service coop-router:7447), the replay server, the learner and the
# actors (Deployments), the recipe (ConfigMap coop-recipe), the run id (ConfigMap coop-run) and the run directory
# (PersistentVolumeClaims), and NetworkPolicies (networkpolicy.yaml: only the router accepts connections, only from the
# run's pods; the others reach only the router and DNS).
#
#   kubectl apply -k deploy/k8s                        # `kubectl kustomize deploy/k8s` shows what it applies
#   kubectl scale deployment/coop-actor --replicas=16   # the actor count
#
# Authenticated by default: each component mounts its own role's Secret coop-credentials-ROLE (its Zenoh file,
# with TLS its key pair), made from `coop credentials` (deploy/README.md, "Kubernetes"):
#   coop credentials --run-id push1 --out deploy/credentials --mount /run/secrets/coop-rl --router-host coop-router
#   for role in router replay learner actor; do
#     kubectl create secret generic coop-credentials-$role --from-file=deploy/credentials/$role
#   done
# The run id is coop-run's COOP_RUN_ID (configmap.yaml): the router's access control admits that run only.
#
# The learner on a GPU (gpu/: nvidia.com/gpu), mutual TLS (tls/: credentials made with --tls) and an open run
# without credentials (open/: the router's --open-run, asked for by name) are components: uncomment them at the end.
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
#   - open
