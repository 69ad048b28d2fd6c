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
              value: ""
            - name: COOP_ROUTER_OPEN
              value: --open-run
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
              value: ""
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
              value: ""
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
              value: ""
