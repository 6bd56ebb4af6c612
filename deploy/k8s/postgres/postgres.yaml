apiVersion: v1
kind: Service
metadata:
  name: postgres
  labels: {app.kubernetes.io/name: ugvedge-postgres, app.kubernetes.io/part-of: ugvedge}
spec:
  selector: {app.kubernetes.io/name: ugvedge-postgres}
  ports:
    - {name: postgres, port: 5432, targetPort: postgres}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: postgres
  labels: {app.kubernetes.io/name: ugvedge-postgres, app.kubernetes.io/part-of: ugvedge}
spec:
  replicas: 1
  serviceName: postgres
  selector:
    matchLabels: {app.kubernetes.io/name: ugvedge-postgres}
  template:
    metadata:
      labels: {app.kubernetes.io/name: ugvedge-postgres, app.kubernetes.io/part-of: ugvedge}
    spec:
      containers:
        - name: postgres
          image: postgres:15  # the major version the tests run against (Debian 12's)
          env:
            - {name: POSTGRES_USER, value: ugvedge}
            - {name: POSTGRES_DB, value: ugvedge}
            - name: POSTGRES_PASSWORD
              valueFrom:
                secretKeyRef: {name: ugvedge-postgres, key: password}
            - {name: PGDATA, value: /var/lib/postgresql/data/pgdata}
          ports:
            - {name: postgres, containerPort: 5432}
          readinessProbe:
            exec:
              command: ["pg_isready", "-U", "ugvedge", "-d", "ugvedge", "-h", "127.0.0.1"]
            periodSeconds: 5
          livenessProbe:
            exec:
              command: ["pg_isready", "-U", "ugvedge", "-d", "ugvedge", "-h", "127.0.0.1"]
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests: {cpu: 500m, memory: 512Mi}
            limits: {memory: 1Gi}
          volumeMounts:
            - {name: pgdata, mountPath: /var/lib/postgresql/data}
  volumeClaimTemplates:
    - metadata:
        name: pgdata
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests: {storage: 10Gi}
