# The Zenoh router every component is a client of (--mode client), reached as coop-router:7447 in the cluster.
# Actors outside the cluster: expose it (type: LoadBalancer or NodePort below) and connect them to that address.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: coop-router
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: coop-router
  template:
    metadata:
      labels:
        app.kubernetes.io/name: coop-router
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 1000
        fsGroup: 1000
      containers:
        - name: router
          image: coop-rl:cpu
          command: ["coop"]
          args: ["router", "--listen", "$(COOP_LISTEN)", "--no-shared-memory", "--zenoh-config", "$(COOP_ZENOH_CONFIG)",
                 "$(COOP_ROUTER_OPEN)"]
          env:
            - name: COOP_LISTEN
              valueFrom:
                configMapKeyRef: {name: coop-run, key: COOP_LISTEN}
            # the role's file in its own Secret (below); the open component (open/) sets it empty
            - name: COOP_ZENOH_CONFIG
              value: /run/secrets/coop-rl/router.json5
            # authenticated (its credentials above); the open component (open/) sets --open-run
            - name: COOP_ROUTER_OPEN
              value: --no-open-run
          volumeMounts:
            - {name: credentials, mountPath: /run/secrets/coop-rl, readOnly: true}
          ports:
            - name: zenoh
              containerPort: 7447
          readinessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 5
          resources:
            requests: {cpu: 500m, memory: 256Mi}
      volumes:
        # this role's credentials only (`coop credentials`, then one Secret per role: deploy/README.md, "Kubernetes")
        - name: credentials
          secret:
            secretName: coop-credentials-router
            defaultMode: 0440
            optional: true  # absent for an open run (open/); otherwise coop says the file is missing
---
apiVersion: v1
kind: Service
metadata:
  name: coop-router
spec:
  # type: LoadBalancer     # for actors outside the cluster
  selector:
    app.kubernetes.io/name: coop-router
  ports:
    - name: zenoh
      port: 7447
      targetPort: zenoh
      protocol: TCP
