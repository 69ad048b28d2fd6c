# The run directories (/runs/<run-id>): the learner's (config.toml, metrics.csv, TensorBoard events, checkpoints,
# which a restarted learner resumes from) and the replay server's (its buffer snapshot, RUN_DIR/replay/, which a
# restarted replay server starts from). Two claims, so that the two pods need not share a node (ReadWriteOnce).
# Sizes: checkpoints of the default 3x256 networks are a few MB each (5 kept); a snapshot is about the size of the buffer
# in memory (replay.yaml), written beside the old one and then renamed: room for two.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: coop-runs
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests:
      storage: 10Gi
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: coop-replay
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests:
      storage: 10Gi
