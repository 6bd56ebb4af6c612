# A simulated pair, one per pod: the world and its two UGVs (the compose services world,
# ugv-front, ugv-rear, with the same commands). Scale it like any Deployment
# (`kubectl scale deployment/sim-pair --replicas=N`): each pod is its own pair, named by
# its pod (--pair-id), with its own world on localhost.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: sim-pair
  labels: {app.kubernetes.io/name: ugvedge-sim-pair, app.kubernetes.io/part-of: ugvedge}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: ugvedge-sim-pair}
  template:
    metadata:
      labels: {app.kubernetes.io/name: ugvedge-sim-pair, app.kubernetes.io/part-of: ugvedge}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001}
      initContainers:
        # a sidecar (restartPolicy: Always): the UGVs start once its startup probe passes, as
        # compose's depends_on waits for the world's health; the containers of a pod share
        # its IPC namespace, as compose's `ipc: service:world` arranges
        - name: world
          image: ugvedge:latest
          imagePullPolicy: IfNotPresent
          restartPolicy: Always
          args: ["world", "--pair", "0", "--no-shm"]
          env:
            - {name: UGVEDGE_SERVICE__HOST, value: 0.0.0.0}  # for the kubelet's probe
          ports:
            - {name: world, containerPort: 50053}
          startupProbe:
            grpc: {port: 50053, service: ugvedge.v1.World}
            periodSeconds: 2
            failureThreshold: 60
          livenessProbe:
            grpc: {port: 50053}
            periodSeconds: 10
            timeoutSeconds: 5
          resources:
            requests: {cpu: 500m, memory: 512Mi}
            limits: {memory: 1Gi}
      containers:
        - name: ugv-front
          image: ugvedge:latest
          imagePullPolicy: IfNotPresent
          # after its episodes the front exits and the pod restarts it: a continuous load
          args: ["ugv", "--role", "front", "--pair", "0", "--scan", "grpc", "--episodes", "5",
                 "--seed-offset", "0", "--seed-step", "1", "--pair-id", "$(POD_NAME)"]
          env: &ugv-env
            - name: POD_NAME
              valueFrom:
                fieldRef: {fieldPath: metadata.name}
            - {name: UGVEDGE_SERVICE__WORLD_HOST, value: 127.0.0.1}
            - {name: UGVEDGE_SERVICE__PROXY_HOST, value: proxy}
          resources: &ugv-resources
            requests: {cpu: 250m, memory: 512Mi}
            limits: {memory: 1Gi}
        - name: ugv-rear
          image: ugvedge:latest
          imagePullPolicy: IfNotPresent
          args: ["ugv", "--role", "rear", "--pair", "0", "--scan", "grpc",
                 "--pair-id", "$(POD_NAME)"]
          env: *ugv-env
          resources: *ugv-resources
