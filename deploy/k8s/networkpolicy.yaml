# Who may talk to whom: every coop component is a Zenoh client of the router (coop-router:7447), so the router is the
# only pod that accepts connections, and only from the run's own pods; the replay server, learner and actors accept
# none and may reach only the router (and the cluster's DNS). Direct links between the other pods, or from anywhere
# else, are refused by the cluster whatever a process asks for. Needs a network plugin that enforces NetworkPolicy
# (Calico, Cilium, ...). Actors outside the cluster: add their addresses to the router's ingress (ipBlock below) and
# expose the router (router.yaml).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: coop-default-deny
spec:
  podSelector:
    matchExpressions:
      - {key: app.kubernetes.io/name, operator: In, values: [coop-router, coop-replay, coop-learner, coop-actor]}
  policyTypes: [Ingress, Egress]
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: coop-router-ingress
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: coop-router
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchExpressions:
              - {key: app.kubernetes.io/name, operator: In, values: [coop-replay, coop-learner, coop-actor]}
        # - ipBlock: {cidr: 203.0.113.0/24}    # actors outside the cluster
      ports:
        - {protocol: TCP, port: 7447}
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: coop-clients-egress
spec:
  podSelector:
    matchExpressions:
      - {key: app.kubernetes.io/name, operator: In, values: [coop-replay, coop-learner, coop-actor]}
  policyTypes: [Egress]
  egress:
    - to:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: coop-router
      ports:
        - {protocol: TCP, port: 7447}
    - to:
        - namespaceSelector: {}
          podSelector:
            matchLabels:
              k8s-app: kube-dns
      ports:
        - {protocol: UDP, port: 53}
        - {protocol: TCP, port: 53}
