# Scales on the service's own saturation signal: pvit6d_queue_rois, the crops (RoIs x views; one
# per RoI at the default PVIT6D_VIEWS 1) admitted and not yet on the device, averaged over the pods.
# It reaches the HPA as a custom metric through the Prometheus adapter (prometheus-adapter/values.yaml
# holds the rule). Target: 16 crops per pod = half of PVIT6D_MAX_BATCH_ROIS (32) waiting behind the
# batch on the device, i.e. the device never idles, far below PVIT6D_MAX_QUEUE_ROIS (256) where
# requests are refused with 503.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: pvit6d
  labels:
    app.kubernetes.io/name: pvit6d
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: pvit6d
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Pods
      pods:
        metric:
          name: pvit6d_queue_rois
        target:
          type: AverageValue
          averageValue: "16"
  behavior:
    # Up at once (a new pod needs minutes to load and warm up), down slowly (one pod per 2 min after
    # 5 min of low queues), so bursts do not make pods come and go.
    scaleUp:
      stabilizationWindowSeconds: 0
      selectPolicy: Max
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
        - type: Percent
          value: 100
          periodSeconds: 60
    scaleDown:
      stabilizationWindowSeconds: 300
      selectPolicy: Min
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
