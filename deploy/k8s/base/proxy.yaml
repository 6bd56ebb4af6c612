# The channel-emulating uplink proxy: `ugvedge proxy` (the compose service `proxy`). Here it
# forwards to the `edge` Service (one edge replica); overlays/fleet makes it route pairs over
# every replica (rendezvous hashing, docs/SCALING.md). One proxy replica: a pair's placement is
# kept per proxy (sticky while its replica is healthy), and the Service could send a pair's two
# UGVs to two proxies, whose placements agree only while their health histories do.
apiVersion: v1
kind: Service
metadata:
  name: proxy
  labels: {app.kubernetes.io/name: ugvedge-proxy, app.kubernetes.io/part-of: ugvedge}
spec:
  selector: {app.kubernetes.io/name: ugvedge-proxy}
  ports:
    - {name: grpc, port: 50052, targetPort: grpc, appProtocol: grpc}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: proxy
  labels: {app.kubernetes.io/name: ugvedge-proxy, app.kubernetes.io/part-of: ugvedge}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: ugvedge-proxy}
  template:
    metadata:
      labels: {app.kubernetes.io/name: ugvedge-proxy, app.kubernetes.io/part-of: ugvedge}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9102"
        prometheus.io/path: /metrics
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001}
      containers:
        - name: proxy
          image: ugvedge:latest
          imagePullPolicy: IfNotPresent
          args: ["proxy"]
          env:
            - {name: UGVEDGE_SERVICE__HOST, value: 0.0.0.0}
            - {name: UGVEDGE_SERVICE__EDGE_HOST, value: edge}
          ports:
            - {name: grpc, containerPort: 50052}
            - {name: metrics, containerPort: 9102}
          readinessProbe:
            grpc: {port: 50052, service: ugvedge.v1.EdgeOffload}
            periodSeconds: 2
          livenessProbe:
            grpc: {port: 50052}
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          resources:
            requests: {cpu: 500m, memory: 256Mi}
            limits: {memory: 512Mi}
