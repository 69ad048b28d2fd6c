# Mutual TLS as well as passwords (deploy/README.md "Authentication"): the router listens on tls/ and every component
# reaches it on tls/coop-router:7447. Each role's Secret then holds, beside its Zenoh file, the run's CA certificate
# and that role's own key pair; only the router's certificate is valid for server authentication, for the names
# given to --router-host:
#   coop credentials --run-id push1 --out deploy/credentials --tls --mount /run/secrets/coop-rl --router-host coop-router
#   for role in router replay learner actor; do
#     kubectl create secret generic coop-credentials-$role --from-file=deploy/credentials/$role
#   done
# Turn it on in ../kustomization.yaml (components:).
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
patches:
  - path: tls-patch.yaml
