# The ugvedge stack on Kubernetes: edge replicas, the uplink proxy and simulated pairs.
# Render: kubectl kustomize deploy/k8s/overlays/dev (or .../fleet); docs/SCALING.md explains
# the layout. The base alone runs one edge on its own SQLite file (no PostgreSQL).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - edge.yaml
  - proxy.yaml
  - sim-pair.yaml
