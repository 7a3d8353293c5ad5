"""Prometheus metrics of one server, in their own CollectorRegistry (tests run several servers).

Base units (seconds, RoIs); every label has a bounded set of values: transport (rest, grpc),
outcome (ok or an ErrorKind value, or cancelled), stage (domain.STAGES), obj_id (the loaded model's
objects only), reason (stable error codes / rejection reasons), precision (the loaded model's
calibrated precisions, as '0.9').

Calibration drift (deploy/prometheus/rules/): `pvit6d_calibrated_poses_total{obj_id,precision,outcome}`
counts the poses judged by calibrated thresholds, `pvit6d_calibration_rejected_ratio{obj_id,precision}`
is the share of the calibration set's poses that those thresholds rejected (1 - accepted / poses), so
an alert can compare the two per object and precision.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

from service.domain import STAGES
from service.errors import ErrorKind
from service.thresholds import precision_label

CONTENT_TYPE = CONTENT_TYPE_LATEST
LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512)
CONFIDENCE_BUCKETS = tuple(round(0.05 * i, 2) for i in range(1, 21))  # 0.05, 0.10, ..., 1.00
TRANSPORTS = ("rest", "grpc")
OUTCOMES = ("ok", "cancelled", *(k.value for k in ErrorKind))
POSE_OUTCOMES = ("accepted", "below_threshold", "not_calibrated")


# The error codes of a bad day (error table in service/errors.py), whose series exist from the start.
PRECREATED_REJECTION_CODES = ("overloaded", "deadline_exceeded", "not_ready", "shutting_down", "engine_hung",
                              "inference_failed", "inference_timeout", "unauthenticated", "body_too_large")


class ServiceMetrics:
    """All metrics of the service; `render()` is the /metrics body."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.request_duration = Histogram(
            "pvit6d_request_duration_seconds", "Time from a request's arrival to its answer.",
            ("transport", "outcome"), buckets=LATENCY_BUCKETS, registry=r)
        self.stage_duration = Histogram(
            "pvit6d_stage_duration_seconds", "Time a request spent in each stage (the stages partition it).",
            ("stage",), buckets=LATENCY_BUCKETS, registry=r)
        self.batch_size = Histogram(
            "pvit6d_batch_size_rois", "RoIs per forward pass.", buckets=BATCH_BUCKETS, registry=r)
        self.batch_crops = Histogram(
            "pvit6d_batch_size_crops", "Crops per forward pass (a RoI at V test-time views is V crops).",
            buckets=BATCH_BUCKETS, registry=r)
        self.batch_duration = Histogram(
            "pvit6d_batch_duration_seconds", "Device time of one forward pass (engine worker).",
            buckets=LATENCY_BUCKETS, registry=r)
        self.queue_rois = Gauge(
            "pvit6d_queue_rois", "Crops (RoIs x views) admitted and not yet on the device (counted against "
            "max_queue_rois).",
            registry=r)
        self.inflight_requests = Gauge(
            "pvit6d_inflight_requests", "Pose requests being answered.", registry=r)
        self.pose_confidence = Histogram(
            "pvit6d_pose_confidence", "Confidence of computed poses, by refined object id.",
            ("obj_id",), buckets=CONFIDENCE_BUCKETS, registry=r)
        self.poses = Counter(
            "pvit6d_poses", "Computed poses by refined object id and outcome.", ("obj_id", "outcome"),
            registry=r)
        self.calibrated_poses = Counter(
            "pvit6d_calibrated_poses", "Computed poses judged by calibrated per-object thresholds, by refined "
            "object id, calibrated precision and outcome.", ("obj_id", "precision", "outcome"), registry=r)
        self.calibration_rejected_ratio = Gauge(
            "pvit6d_calibration_rejected_ratio", "Share of the calibration set's poses of an object that its "
            "calibrated threshold rejected (1 - accepted / poses): the rejection share to expect.",
            ("obj_id", "precision"), registry=r)
        self.calibration_threshold = Gauge(
            "pvit6d_calibration_threshold", "Calibrated confidence threshold of an object (no series: the "
            "object has none, all its poses are rejected as not_calibrated).", ("obj_id", "precision"),
            registry=r)
        self.detections_rejected = Counter(
            "pvit6d_detections_rejected", "Detections that got no pose computed, by reason.", ("reason",),
            registry=r)
        self.requests_rejected = Counter(
            "pvit6d_requests_rejected", "Requests answered with an error, by error code.", ("reason",),
            registry=r)
        self.rois_expired = Counter(
            "pvit6d_rois_expired", "Queued RoIs dropped before the device because their deadline passed.",
            registry=r)
        self.rois_cancelled = Counter(
            "pvit6d_rois_cancelled", "Queued RoIs dropped before the device because the client went away.",
            registry=r)
        self.engine_rois = Counter(
            "pvit6d_engine_rois", "RoIs sent to the device.", registry=r)
        self.batch_failures = Counter(
            "pvit6d_batch_failures", "Forward passes that failed, by reason (exception, watchdog).", ("reason",),
            registry=r)
        self.ready = Gauge("pvit6d_ready", "1 when the service accepts pose requests.", registry=r)
        self.live = Gauge("pvit6d_live", "1 unless the device worker is stuck.", registry=r)
        self.model_info = Info("pvit6d_model", "The loaded model.", registry=r)
        for t in TRANSPORTS:
            self.request_duration.labels(t, "ok")
        for s in STAGES:
            self.stage_duration.labels(s)
        for reason in ("exception", "watchdog"):
            self.batch_failures.labels(reason)
        for reason in ("unknown_object", "box_outside_image"):
            self.detections_rejected.labels(reason)
        for code in PRECREATED_REJECTION_CODES:  # so that rate() sees their first increment
            self.requests_rejected.labels(code)
        self.live.set(1)

    def set_model(self, info: dict[str, Any], obj_ids: Iterable[int]) -> None:
        """Record the loaded model and create the per-object series (so they exist before traffic)."""
        self.model_info.info({k: str(info.get(k, "")) for k in
                              ("name", "variant", "scca", "z_mode", "input_size", "device", "precision",
                               "weights_sha256")})
        for obj_id in obj_ids:
            self.pose_confidence.labels(str(obj_id))
            for outcome in POSE_OUTCOMES:
                self.poses.labels(str(obj_id), outcome)

    def set_calibration(self, calibrations: Any, obj_ids: Iterable[int]) -> None:
        """Per object and stored precision: the expected rejection share and the threshold, and the
        calibrated pose counters (so they exist before traffic). calibrations: a CalibrationSet or None."""
        if calibrations is None:
            return
        for calibration in calibrations.calibrations:
            precision = precision_label(calibration.precision)
            for obj_id in obj_ids:
                label = str(obj_id)
                for outcome in POSE_OUTCOMES:
                    self.calibrated_poses.labels(label, precision, outcome)
                entry = calibration.threshold(obj_id)
                if entry is None:
                    continue
                if entry.poses > 0:
                    self.calibration_rejected_ratio.labels(label, precision).set(1.0 - entry.accepted / entry.poses)
                if entry.threshold is not None:
                    self.calibration_threshold.labels(label, precision).set(entry.threshold)

    def count_pose(self, obj_id: str, outcome: str, precision: float | None) -> None:
        """One computed pose's outcome (accepted, below_threshold, not_calibrated); precision: the calibrated
        precision it was judged at (None: a global threshold)."""
        self.poses.labels(obj_id, outcome).inc()
        if precision is not None:
            self.calibrated_poses.labels(obj_id, precision_label(precision), outcome).inc()

    def observe_request(self, transport: str, outcome: str, seconds: float, code: str | None = None) -> None:
        """One answered request (outcome 'ok', 'cancelled' or an ErrorKind value; code for errors)."""
        self.request_duration.labels(transport, outcome).observe(seconds)
        if code is not None:
            self.requests_rejected.labels(code).inc()

    def render(self) -> bytes:
        return generate_latest(self.registry)
