# The proxy in front of every edge replica: pairs routed by rendezvous hashing over the
# replicas listed in the ConfigMap edge-replicas, health from each replica's gRPC health
# service (docs/SCALING.md "How pairs map to replicas").
apiVersion: apps/v1
kind: Deployment
metadata:
  name: proxy
spec:
  template:
    spec:
      containers:
        - name: proxy
          env:
            - {name: UGVEDGE_SERVICE__EDGE_TARGETS_FILE, value: /etc/ugvedge/edge-replicas/targets}
          volumeMounts:
            - {name: edge-replicas, mountPath: /etc/ugvedge/edge-replicas, readOnly: true}
      volumes:
        - name: edge-replicas
          configMap: {name: edge-replicas}
