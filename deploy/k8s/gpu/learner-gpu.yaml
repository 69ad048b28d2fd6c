apiVersion: apps/v1
kind: Deployment
metadata:
  name: coop-learner
spec:
  template:
    spec:
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: learner
          image: coop-rl:cuda
          env:
            - name: COOP_DEVICE
              value: cuda
          resources:
            limits:
              nvidia.com/gpu: 1
