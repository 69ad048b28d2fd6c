# An open run, asked for by name: no credentials (no Secrets needed), the router started with --open-run, so anyone
# who reaches the router's port may join the run. For a cluster network you trust only; the NetworkPolicies still
# apply. Turn it on in ../kustomization.yaml (components:) instead of making the run's credentials.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
patches:
  - path: open-patch.yaml
