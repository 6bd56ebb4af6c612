# The edge: `ugvedge edge` (the compose service `edge`). A StatefulSet so that every replica
# has a stable name (edge-0, edge-1, ... at edge-N.edge-replicas), which the proxy's pair
# router hashes over (overlays/fleet lists them); the `edge` Service is the fleet's front door
# for the admin API and, with one replica (base, dev), the proxy's upstream (docs/SCALING.md).
apiVersion: v1
kind: Service
metadata:
  name: edge
  labels: {app.kubernetes.io/name: ugvedge-edge, app.kubernetes.io/part-of: ugvedge}
spec:
  selector: {app.kubernetes.io/name: ugvedge-edge}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: grpc}
    - {name: admin, port: 8000, targetPort: admin}
---
# Headless: one DNS name per ready replica (edge-0.edge-replicas, ...).
apiVersion: v1
kind: Service
metadata:
  name: edge-replicas
  labels: {app.kubernetes.io/name: ugvedge-edge, app.kubernetes.io/part-of: ugvedge}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: ugvedge-edge}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: grpc}
    - {name: admin, port: 8000, targetPort: admin}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: edge
  labels: {app.kubernetes.io/name: ugvedge-edge, app.kubernetes.io/part-of: ugvedge}
spec:
  replicas: 1
  serviceName: edge-replicas
  podManagementPolicy: Parallel  # replicas are independent: start and replace them together
  selector:
    matchLabels: {app.kubernetes.io/name: ugvedge-edge}
  template:
    metadata:
      labels: {app.kubernetes.io/name: ugvedge-edge, app.kubernetes.io/part-of: ugvedge}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # drain: health NOT_SERVING, pending slots answered, UGVs told to stop, store flushed
      terminationGracePeriodSeconds: 30
      securityContext: {runAsNonRoot: true, runAsUser: 10001, fsGroup: 10001}
      containers:
        - name: edge
          image: ugvedge:latest  # docker/Dockerfile; ENTRYPOINT is `ugvedge`
          imagePullPolicy: IfNotPresent
          args: ["edge"]
          env:
            - {name: UGVEDGE_SERVICE__HOST, value: 0.0.0.0}
            - {name: UGVEDGE_PATHS__DB_PATH, value: /data/ugvedge.sqlite3}
            # shared store (overlays/fleet): its URL from the ConfigMap, its password through
            # libpq's own PGPASSWORD from a Secret; both absent = the SQLite file above
            - name: UGVEDGE_PATHS__DB_URL
              valueFrom:
                configMapKeyRef: {name: ugvedge-store, key: db-url, optional: true}
            - name: PGPASSWORD
              valueFrom:
                secretKeyRef: {name: ugvedge-postgres, key: password, optional: true}
            # one admin token for every replica (else each generates and keeps its own)
            - name: UGVEDGE_EDGE__ADMIN_TOKEN
              valueFrom:
                secretKeyRef: {name: ugvedge-admin, key: token, optional: true}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: admin, containerPort: 8000}
          # the standard gRPC health service the edge serves (`ugvedge health edge` asks the
          # same): SERVING once models are loaded and both ports are up, NOT_SERVING while it
          # drains, so a draining replica leaves the Service at once
          startupProbe:
            grpc: {port: 50051, service: ugvedge.v1.EdgeOffload}
            periodSeconds: 2
            failureThreshold: 60  # loading torch and the policies: up to 2 minutes
          readinessProbe:
            grpc: {port: 50051, service: ugvedge.v1.EdgeOffload}
            periodSeconds: 2
            failureThreshold: 2
          livenessProbe:
            grpc: {port: 50051}
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          # CPU: one whole core, requests = limits (Guaranteed QoS; with the kubelet's static
          # CPU manager policy an exclusive core), the unit DESIGN.md sizes a replica in
          # (docs/SCALING.md "Capacity"); memory: the shipped-policy edge's resident size
          # with headroom (docs/SCALING.md)
          resources:
            requests: {cpu: "1", memory: 1Gi}
            limits: {cpu: "1", memory: 1Gi}
          volumeMounts:
            - {name: data, mountPath: /data}
      volumes:
        # the SQLite file (base, dev) and a generated admin token; with the shared store it
        # holds nothing that must outlive the pod
        - name: data
          emptyDir: {}
