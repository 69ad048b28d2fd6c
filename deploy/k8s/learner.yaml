# The learner: one replica (strategy Recreate), its run directory on the PVC coop-runs. It runs deploy/learner.sh,
# which resumes from the checkpoint there when a pod is restarted or rescheduled. On a GPU: the component gpu/
# (nvidia.com/gpu: 1, the CUDA image, --device cuda); here --device auto trains on the CPU.
#
# The run's end: the learner stops the replay server and the actors at the budget and exits 0; a Deployment
# restarts its pods whatever their exit, so delete the workloads once the run is over (`kubectl delete deployment
# -l app.kubernetes.io/part-of=coop-rl`); the run directory stays on the PVC.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: coop-learner
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: coop-learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: coop-learner
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 1000
        fsGroup: 1000
      terminationGracePeriodSeconds: 60
      containers:
        - name: learner
          image: coop-rl:cpu
          command: ["/opt/coop-rl/deploy/learner.sh"]
          args:
            - /runs/$(COOP_RUN_ID)
            - --config
            - /etc/coop-rl/recipe.toml
            - --run-id
            - $(COOP_RUN_ID)
            - --mode
            - client
            - --connect
            - $(COOP_ENDPOINT)
            - --device
            - $(COOP_DEVICE)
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
            - name: COOP_DEVICE
              value: auto
            # the role's file in its own Secret (below); the open component (open/) sets it empty
            - name: COOP_ZENOH_CONFIG
              value: /run/secrets/coop-rl/learner.json5
          volumeMounts:
            - {name: recipe, mountPath: /etc/coop-rl, readOnly: true}
            - {name: runs, mountPath: /runs}
            - {name: credentials, mountPath: /run/secrets/coop-rl, readOnly: true}
          resources:
            requests: {cpu: "2", memory: 4Gi}
      volumes:
        - name: recipe
          configMap:
            name: coop-recipe
        - name: runs
          persistentVolumeClaim:
            claimName: coop-runs
        # this role's credentials only (`coop credentials`, then one Secret per role: deploy/README.md, "Kubernetes")
        - name: credentials
          secret:
            secretName: coop-credentials-learner
            defaultMode: 0440
            optional: true  # absent for an open run (open/); otherwise coop says the file is missing
