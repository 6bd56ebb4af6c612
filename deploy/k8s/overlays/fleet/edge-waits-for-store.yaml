# With a shared store the edge needs its URL and password: not optional here, so a missing
# ConfigMap or Secret keeps the pod from starting (it would silently fall back to SQLite).
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: edge
spec:
  template:
    spec:
      containers:
        - name: edge
          env:
            - name: UGVEDGE_PATHS__DB_URL
              valueFrom:
                configMapKeyRef: {name: ugvedge-store, key: db-url, optional: false}
            - name: PGPASSWORD
              valueFrom:
                secretKeyRef: {name: ugvedge-postgres, key: password, optional: false}
            - name: UGVEDGE_EDGE__ADMIN_TOKEN
              valueFrom:
                secretKeyRef: {name: ugvedge-admin, key: token, optional: false}
