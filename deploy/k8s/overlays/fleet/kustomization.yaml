# Edge replicas sharing an in-cluster PostgreSQL store, the proxy routing pairs over them, and
# several simulated pairs.
# Create the Secrets first (docs/SCALING.md), then: kubectl apply -k deploy/k8s/overlays/fleet
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
  - ../../postgres
  - store.yaml
  - edge-replicas.yaml
replicas:
  - {name: edge, count: 2}
  - {name: sim-pair, count: 4}
patches:
  - path: edge-waits-for-store.yaml
  - path: proxy-routes.yaml
