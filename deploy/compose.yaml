# The pose service with its monitoring: Prometheus scrapes it, Grafana shows the dashboard.
#
#   docker compose -f deploy/compose.yaml up --build -d          CPU image
#   VARIANT=cuda docker compose -f deploy/compose.yaml -f deploy/compose.gpu.yaml up --build -d
#
# REST http://localhost:8000, gRPC localhost:50051, Prometheus http://127.0.0.1:9090,
# Grafana http://127.0.0.1:3000 (dashboard "pvit6d pose service"; anonymous viewer access, admin
# login admin/admin on first start, which Grafana asks to change). Secrets (PVIT6D_API_TOKEN) go in
# deploy/pvit6d.env, which is optional and never committed.
name: pvit6d

services:
  pvit6d:
    build:
      context: ..
      dockerfile: Dockerfile
      args:
        VARIANT: ${VARIANT:-cpu}
    image: pvit6d:${VARIANT:-cpu}
    # The same hardening as the Kubernetes pod: numeric non-root user, read-only root filesystem
    # with a tmpfs at /tmp ($TMPDIR, where the gRPC contract is compiled), no capabilities.
    user: "10001:10001"
    read_only: true
    tmpfs:
      - /tmp:size=256m,mode=1777
    cap_drop: [ALL]
    security_opt:
      - no-new-privileges:true
    # tini as PID 1 forwards SIGTERM to the service and reaps children.
    init: true
    environment:
      PVIT6D_DEVICE: ${PVIT6D_DEVICE:-auto}
      PVIT6D_LOG_LEVEL: info
      PVIT6D_DRAIN_TIMEOUT_S: "30"
    env_file:
      - path: ./pvit6d.env
        required: false
    ports:
      - "8000:8000"
      - "50051:50051"
    # SIGTERM, then up to PVIT6D_DRAIN_TIMEOUT_S (30 s) to answer what was accepted; SIGKILL after 45 s
    # (Docker's default is 10 s, too short for the drain).
    stop_signal: SIGTERM
    stop_grace_period: 45s
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v2.53.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus/rules:/etc/prometheus/rules:ro
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      - pvit6d
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.1.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/pvit6d.json
      GF_USERS_ALLOW_SIGN_UP: "false"
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:3000:3000"
    depends_on:
      - prometheus
    restart: unless-stopped

volumes:
  prometheus-data:
  grafana-data:
