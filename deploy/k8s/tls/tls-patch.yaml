apiVersion: v1
kind: ConfigMap
metadata:
  name: coop-run
data:
  COOP_LISTEN: tls/0.0.0.0:7447
  COOP_ENDPOINT: tls/coop-router:7447
