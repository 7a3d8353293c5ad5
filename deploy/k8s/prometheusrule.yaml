# Prometheus Operator: the confidence-drift alerts of deploy/prometheus/rules/confidence-drift.yml
# (the compose stack loads that file; tests/deploy/test_k8s.py checks that these groups are the same).
# `release: prometheus` matches kube-prometheus-stack's default ruleSelector (change it to yours).
apiVersion: monitoring.coreos.com/v1
kind: PrometheusRule
metadata:
  name: pvit6d-confidence-drift
  labels:
    app.kubernetes.io/name: pvit6d
    release: prometheus
spec:
  groups:
  - name: pvit6d-confidence-drift
    rules:
    - alert: PoseRejectionAboveCalibration
      expr: |
        (
          sum by (obj_id, precision) (increase(pvit6d_calibrated_poses_total{outcome!="accepted"}[1h]))
          / sum by (obj_id, precision) (increase(pvit6d_calibrated_poses_total[1h]))
        )
        > on (obj_id, precision)
          (max by (obj_id, precision) (pvit6d_calibration_rejected_ratio) + 0.2)
        and on (obj_id, precision)
          sum by (obj_id, precision) (increase(pvit6d_calibrated_poses_total[1h])) >= 50
      for: 15m
      labels:
        severity: warning
      annotations:
        summary: 'Object {{ $labels.obj_id }}: {{ $value | humanizePercentage }} of its poses rejected in the last hour (calibrated precision {{ $labels.precision }})'
        description: 'Its calibration rejected far fewer on the calibration set (pvit6d_calibration_rejected_ratio). The scenes, lighting or camera may have moved away from what the model was calibrated on: check the images, recalibrate (pvit6d calibrate) or retrain.'
    - alert: PoseConfidenceMedianFalling
      expr: |
        histogram_quantile(0.5, sum by (obj_id, le) (rate(pvit6d_pose_confidence_bucket[1h])))
        < on (obj_id)
          histogram_quantile(0.5, sum by (obj_id, le) (rate(pvit6d_pose_confidence_bucket[1d] offset 1h))) - 0.1
        and on (obj_id)
          sum by (obj_id) (increase(pvit6d_pose_confidence_count[1h])) >= 50
      for: 30m
      labels:
        severity: warning
      annotations:
        summary: 'Object {{ $labels.obj_id }}: median pose confidence {{ $value | printf "%.2f" }} in the last hour, more than 0.1 under the day before'
        description: The model is less sure of this object than it was (pvit6d_pose_confidence). Fewer of its poses pass their thresholds; check the images and the detector.
