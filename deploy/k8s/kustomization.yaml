# kubectl apply -k deploy/k8s   (the pvit6d namespace and everything in it; see deploy/README.md)
# The Prometheus adapter rule (prometheus-adapter/values.yaml) is installed separately, with Helm,
# in the monitoring stack's namespace.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: pvit6d
labels:
  - pairs:
      app.kubernetes.io/part-of: pvit6d
    includeSelectors: false
resources:
  - namespace.yaml
  - configmap.yaml
  - deployment.yaml
  - service-http.yaml
  - service-grpc.yaml
  - hpa.yaml
  - pdb.yaml
  - servicemonitor.yaml
  - prometheusrule.yaml
# Where the cluster pulls the image from: push `docker build --build-arg VARIANT=cuda` there.
images:
  - name: pvit6d
    newName: pvit6d
    newTag: 0.1.0-cuda
