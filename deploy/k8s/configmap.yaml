# The run: its id (every key is namespaced by it; the run directory is /runs/<id> on the PVCs), its endpoints
# and its recipe.
# A new run: change COOP_RUN_ID (and the recipe), make its credentials (`coop credentials --run-id NEW ...` and the
# Secrets coop-credentials-ROLE again, kustomization.yaml), then `kubectl apply -k deploy/k8s` and restart the
# workloads (`kubectl rollout restart deployment -l app.kubernetes.io/part-of=coop-rl`).
# recipe.toml is deploy/fetch_push.toml (tests/unit/test_deploy.py keeps them equal); another recipe:
#   kubectl create configmap coop-recipe --from-file=recipe.toml=deploy/robosuite_lift.toml --dry-run=client -o yaml | kubectl apply -f -
apiVersion: v1
kind: ConfigMap
metadata:
  name: coop-run
data:
  COOP_RUN_ID: push1
  # Where the router listens and where every component reaches it (the Service coop-router). The tls component
  # (tls/kustomization.yaml) turns both to tls/.
  COOP_LISTEN: tcp/0.0.0.0:7447
  COOP_ENDPOINT: tcp/coop-router:7447
---
apiVersion: v1
kind: ConfigMap
metadata:
  name: coop-recipe
data:
  recipe.toml: |
    # FetchPush-v4 with the baselines recipe at the effective batch of its 2-worker runs, the reference's normaliser
    # and update order, 3-step returns and 2 hidden layers of 256 (docs/performance.md, the FetchPush protocol):
    #   coop train --config deploy/fetch_push.toml --run-dir runs/push
    # Measured on a 2-core machine (protocol seeds 1-3, 2026-12-20, the fourth run): 90% eval success at 220k / 200k /
    # 240k env steps, 8.4 / 8.1 / 10.7 min (the recipe before, benchmarks/recipes/fetch_push_n_step3.toml, 3 hidden
    # layers: 320k / 20.6, 270k / 17.1, 230k / 14.4 min).
    [run]
    actors = 2
    total_env_steps = 800000
    eval_every = 10000
    eval_episodes = 20

    [env]
    env = "FetchPush-v4"

    [actor]
    envs_per_actor = 2

    [replay]
    capacity = 1000000
    samples_per_insert = 100.0

    [learner]
    layers = 2  # hidden layers of the actor and the critic (the reference: 3)
    batch_size = 512
    normalizer_source = "episodes"  # each new transition counted once (after HER), not every training sample
    parallel_update = true  # the actor's and critic's steps from the same critic, in two threads
    n_step = 3  # HER-relabelled rewards summed over up to 3 steps, bootstrapped with gamma^n (no off-policy correction)
