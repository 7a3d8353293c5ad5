# Prometheus of the compose stack (deploy/compose.yaml mounts this file at
# /etc/prometheus/prometheus.yml and rules/ beside it). One job: the pose service's /metrics on its
# REST port, reached by its compose service name; the alerting rules of rules/ (confidence drift).
# tests/deploy/test_prometheus.py runs a real Prometheus with this file and rules/, only the target
# rewritten to its test server's 127.0.0.1 port and the interval shortened.
global:
  scrape_interval: 5s
  scrape_timeout: 4s
  evaluation_interval: 15s

rule_files:
  - rules/*.yml  # relative to this file

scrape_configs:
  - job_name: pvit6d
    metrics_path: /metrics
    scheme: http
    static_configs:
      - targets: ["pvit6d:8000"]
        labels:
          service: pvit6d
