# Confidence drift of the pose service: Prometheus alerting rules. The compose Prometheus loads this
# file (deploy/prometheus/prometheus.yml, rule_files); Kubernetes gets the same groups as a
# PrometheusRule (deploy/k8s/prometheusrule.yaml). tests/deploy/test_alert_rules.py runs
# `promtool test rules` on synthetic series against it.
#
# - PoseRejectionAboveCalibration: over the last hour an object's poses judged by calibrated
#   thresholds (pvit6d_calibrated_poses_total) were rejected more than 20 percentage points more
#   often than on the calibration set (pvit6d_calibration_rejected_ratio, 1 - accepted / poses), on
#   at least 50 poses (with 50 poses a share near 0.5 has a standard error of 0.07, so 0.2 is about
#   3 of them). The images no longer look like those the model was calibrated on.
# - PoseConfidenceMedianFalling: an object's median pose confidence over the last hour fell more than
#   0.1 below its median over the day before that hour (histogram_quantile over
#   pvit6d_pose_confidence, buckets every 0.05), on at least 50 poses in the hour. Needs a day of
#   history; it also sees drift where the request sets its own global threshold.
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
          summary: "Object {{ $labels.obj_id }}: {{ $value | humanizePercentage }} of its poses rejected in the last hour (calibrated precision {{ $labels.precision }})"
          description: "Its calibration rejected far fewer on the calibration set (pvit6d_calibration_rejected_ratio). The scenes, lighting or camera may have moved away from what the model was calibrated on: check the images, recalibrate (pvit6d calibrate) or retrain."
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
          summary: "Object {{ $labels.obj_id }}: median pose confidence {{ $value | printf \"%.2f\" }} in the last hour, more than 0.1 under the day before"
          description: "The model is less sure of this object than it was (pvit6d_pose_confidence). Fewer of its poses pass their thresholds; check the images and the detector."
