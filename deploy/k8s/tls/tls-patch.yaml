apiVersion: v1
kind: ConfigMap
metadata:
  name: coop-run
data:
  COOP_LISTEN: tls/0.0.0.0:7447
  COOP_ENDPOINT: tls/coop-router:7447
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: coop-router
spec:
  template:
    spec:
      containers:
        - name: router
          env:
            - name: COOP_ZENOH_CONFIG
              value: deploy/zenoh/router.json5
            - name: COOP_ROUTER_OPEN
              value: --no-open-run
          volumeMounts:
            - {name: certs, mountPath: /opt/coop-rl/deploy/certs, readOnly: true}
      volumes:
        - name: certs
          secret:
            secretName: coop-certs
            defaultMode: 0440
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: coop-replay
spec:
  template:
    spec:
      containers:
        - name: replay
          env:
            - name: COOP_ZENOH_CONFIG
              value: deploy/zenoh/replay.json5
          volumeMounts:
            - {name: certs, mountPath: /opt/coop-rl/deploy/certs, readOnly: true}
      volumes:
        - name: certs
          secret:
            secretName: coop-certs
            defaultMode: 0440
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: coop-learner
spec:
  template:
    spec:
      containers:
        - name: learner
          env:
            - name: COOP_ZENOH_CONFIG
              value: deploy/zenoh/learner.json5
          volumeMounts:
            - {name: certs, mountPath: /opt/coop-rl/deploy/certs, readOnly: true}
      volumes:
        - name: certs
          secret:
            secretName: coop-certs
            defaultMode: 0440
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: coop-actor
spec:
  template:
    spec:
      containers:
        - name: actor
          env:
            - name: COOP_ZENOH_CONFIG
              value: deploy/zenoh/actor.json5
          volumeMounts:
            - {name: certs, mountPath: /opt/coop-rl/deploy/certs, readOnly: true}
      volumes:
        - name: certs
          secret:
            secretName: coop-certs
            defaultMode: 0440
