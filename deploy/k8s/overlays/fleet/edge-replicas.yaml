# The edge replicas the proxy routes pairs over (uplink_proxy/router.py): one host:port per
# line, the StatefulSet's stable names (edge-N.edge-replicas). The proxy re-reads the mounted
# file when it changes, so `kubectl scale statefulset/edge --replicas=3` goes with adding
# edge-2.edge-replicas:50051 here (kubectl edit configmap/edge-replicas); the kubelet updates
# the mounted file within its sync period (about a minute) and the proxy takes it up at its
# next probe, without a restart. A listed replica that is not ready (no DNS name yet, or its
# health NOT_SERVING) is out of the healthy set and gets no pairs.
apiVersion: v1
kind: ConfigMap
metadata:
  name: edge-replicas
  labels: {app.kubernetes.io/part-of: ugvedge}
data:
  targets: |
    edge-0.edge-replicas:50051
    edge-1.edge-replicas:50051
