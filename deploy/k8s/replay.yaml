# The replay server: one replica, never two at once (strategy Recreate: the old pod is gone before a new one
# starts). Its buffer snapshot lives on the PVC coop-replay, so a rescheduled pod starts where the last one was.
# Memory: the buffer is allocated at start for the recipe's [replay] capacity, float32 (1M FetchPush transitions:
# about 145 bytes each, 0.15 GB; robosuite tasks have longer observations), plus the batches in flight.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: coop-replay
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: coop-replay
  template:
    metadata:
      labels:
        app.kubernetes.io/name: coop-replay
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 1000
        fsGroup: 1000
      terminationGracePeriodSeconds: 60
      containers:
        - name: replay
          image: coop-rl:cpu
          command: ["coop"]
          args:
            - replay
            - --config
            - /etc/coop-rl/recipe.toml
            - --run-id
            - $(COOP_RUN_ID)
            - --run-dir
            - /runs/$(COOP_RUN_ID)
            - --mode
            - client
            - --connect
            - $(COOP_ENDPOINT)
            - --no-shared-memory
            - --zenoh-config
            - $(COOP_ZENOH_CONFIG)
          env:
            - name: COOP_RUN_ID
              valueFrom:
                configMapKeyRef: {name: coop-run, key: COOP_RUN_ID}
            - name: COOP_ENDPOINT
              valueFrom:
                configMapKeyRef: {name: coop-run, key: COOP_ENDPOINT}
            # the role's file in its own Secret (below); the open component (open/) sets it empty
            - name: COOP_ZENOH_CONFIG
              value: /run/secrets/coop-rl/replay.json5
            - name: OMP_NUM_THREADS
              value: "1"
          volumeMounts:
            - {name: recipe, mountPath: /etc/coop-rl, readOnly: true}
            - {name: runs, mountPath: /runs}
            - {name: credentials, mountPath: /run/secrets/coop-rl, readOnly: true}
          resources:
            requests: {cpu: "1", memory: 2Gi}
      volumes:
        - name: recipe
          configMap:
            name: coop-recipe
        - name: runs
          persistentVolumeClaim:
            claimName: coop-replay
        # this role's credentials only (`coop credentials`, then one Secret per role: deploy/README.md, "Kubernetes")
        - name: credentials
          secret:
            secretName: coop-credentials-replay
            defaultMode: 0440
            optional: true  # absent for an open run (open/); otherwise coop says the file is missing
