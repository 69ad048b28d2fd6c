# The actors: replicas is the actor count (`kubectl scale deployment/coop-actor --replicas=N`). No --actor-id:
# `coop actor` without one picks an id of its own, unique in the run, from its Zenoh session (the multi-machine
# work of issue 15), so replicas need no ordinal (no StatefulSet). One actor per core: it steps the recipe's
# envs_per_actor environments in lockstep on one thread (OMP_NUM_THREADS=1), so request one CPU each.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: coop-actor
spec:
  replicas: 4
  selector:
    matchLabels:
      app.kubernetes.io/name: coop-actor
  template:
    metadata:
      labels:
        app.kubernetes.io/name: coop-actor
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 1000
        fsGroup: 1000
      containers:
        - name: actor
          image: coop-rl:cpu
          command: ["coop"]
          args:
            - actor
            - --config
            - /etc/coop-rl/recipe.toml
            - --run-id
            - $(COOP_RUN_ID)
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
              value: /run/secrets/coop-rl/actor.json5
            - name: OMP_NUM_THREADS
              value: "1"
          volumeMounts:
            - {name: recipe, mountPath: /etc/coop-rl, readOnly: true}
            - {name: credentials, mountPath: /run/secrets/coop-rl, readOnly: true}
          resources:
            requests: {cpu: "1", memory: 1Gi}
            limits: {memory: 2Gi}
      volumes:
        - name: recipe
          configMap:
            name: coop-recipe
        # this role's credentials only (`coop credentials`, then one Secret per role: deploy/README.md, "Kubernetes")
        - name: credentials
          secret:
            secretName: coop-credentials-actor
            defaultMode: 0440
            optional: true  # absent for an open run (open/); otherwise coop says the file is missing
