# Burstable instead of a reserved core: a laptop cluster shares its cores anyway.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: edge
spec:
  template:
    spec:
      containers:
        - name: edge
          resources:
            requests: {cpu: 250m, memory: 1Gi}
            limits: {cpu: "2", memory: 1Gi}
