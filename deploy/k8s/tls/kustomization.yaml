# Mutual TLS and the router's access control (deploy/zenoh/*.json5, deploy/README.md "Authentication"): every
# component gets its role's Zenoh configuration and the certificates from the Secret coop-certs, mounted where
# those files look for them (deploy/certs/ under the image's working directory). The certificates' SAN must name
# the router as the components reach it, coop-router (and any outside address):
#   COOP_TLS_SAN=DNS:localhost,IP:127.0.0.1,DNS:coop-router deploy/make_test_ca.sh deploy/certs
#   kubectl create secret generic coop-certs --from-file=deploy/certs
# Turn it on in ../kustomization.yaml (components:).
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
patches:
  - path: tls-patch.yaml
