# PostgreSQL inside the cluster, for the edges' shared store (overlays/fleet). Its password
# comes from the Secret ugvedge-postgres (key: password), created outside these files
# (docs/SCALING.md); for a PostgreSQL outside the cluster leave this out and point the
# ugvedge-store ConfigMap at it.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - postgres.yaml
