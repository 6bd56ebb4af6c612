# One edge on its own SQLite file, one proxy, one simulated pair, sized for a laptop cluster
# (kind, minikube): kubectl apply -k deploy/k8s/overlays/dev
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
patches:
  - path: small.yaml
