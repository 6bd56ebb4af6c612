# Where the edges' shared store is (edge_service/store.py): no password here, the edges get it
# from the Secret ugvedge-postgres as libpq's PGPASSWORD. For an external PostgreSQL, put its
# URL here and leave ../../postgres out of kustomization.yaml.
apiVersion: v1
kind: ConfigMap
metadata:
  name: ugvedge-store
  labels: {app.kubernetes.io/part-of: ugvedge}
data:
  db-url: postgresql://ugvedge@postgres:5432/ugvedge
