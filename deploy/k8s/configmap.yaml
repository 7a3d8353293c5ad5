# Service settings (service/README.md, "Settings"), read by the pods through envFrom. Changing it
# does not restart pods: `kubectl rollout restart deployment/pvit6d -n pvit6d` after an edit.
# Never put PVIT6D_API_TOKEN or TLS keys here: the token comes from the optional Secret
# pvit6d-api-token (see deployment.yaml), TLS files from a mounted Secret.
apiVersion: v1
kind: ConfigMap
metadata:
  name: pvit6d-settings
  labels:
    app.kubernetes.io/name: pvit6d
data:
  PVIT6D_DEVICE: "cuda"
  PVIT6D_PRECISION: "auto"
  PVIT6D_HOST: "0.0.0.0"
  PVIT6D_HTTP_PORT: "8000"
  PVIT6D_GRPC_PORT: "50051"
  # torch threads = the container's CPU limit (0 would count the node's cores, not the limit).
  PVIT6D_TORCH_THREADS: "4"
  PVIT6D_PREPROCESS_WORKERS: "2"
  PVIT6D_WARMUP_BATCH_SIZES: "1,8,32"
  PVIT6D_MAX_BATCH_ROIS: "32"
  PVIT6D_MAX_WAIT_MS: "5"
  PVIT6D_MAX_QUEUE_ROIS: "256"
  PVIT6D_RETRY_AFTER_S: "1"
  PVIT6D_WATCHDOG_S: "60"
  # "auto": the model's calibrated per-object thresholds when it carries a calibration, else 0; a number
  # is one threshold for every object. A request may set min_confidence or min_precision.
  PVIT6D_MIN_CONFIDENCE: "auto"
  # Fits each translation to its detection box; "false" where the detector's boxes are loose.
  PVIT6D_BOX_FIT: "true"
  # Crops per detection (1, 3, 5, 9): 9 is the most accurate, for about 8x the compute; a request may choose.
  # Each detection counts as that many crops against MAX_BATCH_ROIS and MAX_QUEUE_ROIS, so with 9 raise
  # PVIT6D_MAX_QUEUE_ROIS to 900 (100 detections x 9) or the service refuses to start.
  PVIT6D_VIEWS: "1"
  PVIT6D_DRAIN_TIMEOUT_S: "30"
  # The HTTP edge against hostile clients (service/README.md, "Settings"): request heads must arrive
  # within 10 s (slowloris), bodies at 16 KiB/s after 10 s; open connections are capped (REST beyond it:
  # 503 + Retry-After; gRPC: closed at accept) and gRPC calls per connection (clients queue beyond it).
  PVIT6D_HEADER_TIMEOUT_S: "10"
  PVIT6D_BODY_TIMEOUT_S: "10"
  PVIT6D_BODY_MIN_RATE_BYTES_S: "16384"
  PVIT6D_MAX_CONNECTIONS: "4096"
  PVIT6D_GRPC_MAX_CONNECTIONS: "1024"
  PVIT6D_GRPC_MAX_CONCURRENT_STREAMS: "100"
  # gRPC clients reconnect every 5 min (GOAWAY), so that their connections spread over new replicas.
  PVIT6D_GRPC_MAX_CONNECTION_AGE_S: "300"
  PVIT6D_GRPC_MAX_CONNECTION_AGE_GRACE_S: "30"
  PVIT6D_LOG_LEVEL: "info"
  PVIT6D_ACCESS_LOG: "false"
