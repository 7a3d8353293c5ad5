"""A small client of the pose service, over HTTP (httpx) or gRPC; both return the REST answer shape.

    from pvit6d.client import HttpPoseClient, GrpcPoseClient
    with HttpPoseClient("http://127.0.0.1:8000") as client:
        answer = client.estimate("scene.png", camera=(600, 600, 320, 240),
                                 detections=[{"obj_id": 1, "bbox": [100, 120, 80, 60]}])
    answer["poses"][0]["R"], answer["poses"][0]["t"]   # row-major 3x3, millimetres

camera: (fx, fy, cx, cy), a 3x3 K, or the REST / gRPC JSON `camera`: {"fx", "fy", "cx", "cy"}, {"K": 3x3}
or {"K": {"values": [9, row-major]}}. detections:
dicts {obj_id, bbox [x, y, w, h] px, score?} or objects with those attributes. image: PNG/JPEG
bytes or a file path. A failed call raises PoseServiceError with the service's stable `code`.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pvit6d.grpc_stubs import ERROR_CODE_METADATA_KEY, load_contract


class PoseServiceError(RuntimeError):
    """An error answer: status (HTTP int or gRPC status name), stable code, message."""

    def __init__(self, status: int | str, code: str, message: str, retry_after_s: float | None = None) -> None:
        super().__init__(f"{status} {code}: {message}")
        self.status = status
        self.code = code
        self.message = message
        self.retry_after_s = retry_after_s


def _image_bytes(image: bytes | str | Path) -> bytes:
    if isinstance(image, (bytes, bytearray, memoryview)):
        return bytes(image)
    path = Path(image)
    if not path.is_file():
        raise FileNotFoundError(f"image not found: {path}")
    return path.read_bytes()


def camera_dict(camera: Any) -> dict[str, Any]:
    """(fx, fy, cx, cy) | 3x3 K | dict -> the REST `camera` object."""
    if isinstance(camera, dict):
        return dict(camera)
    arr = np.asarray(camera, dtype=np.float64)
    if arr.shape == (4,):
        return dict(zip(("fx", "fy", "cx", "cy"), (float(v) for v in arr), strict=True))
    if arr.shape in ((3, 3), (9,)):
        return {"K": arr.reshape(3, 3).tolist()}
    raise ValueError(f"camera must be (fx, fy, cx, cy), a 3x3 K or a dict, got shape {arr.shape}")


def detection_dicts(detections: Iterable[Any]) -> list[dict[str, Any]]:
    """Dicts or objects with obj_id, bbox, score -> the REST `detections` list."""
    out = []
    for d in detections:
        if isinstance(d, dict):
            item = {"obj_id": int(d["obj_id"]), "bbox": [float(v) for v in d["bbox"]]}
            score = d.get("score")
        else:
            item = {"obj_id": int(d.obj_id), "bbox": [float(v) for v in np.asarray(d.bbox).reshape(-1)]}
            score = getattr(d, "score", None)
        if score is not None:
            item["score"] = float(score)
        out.append(item)
    return out


def request_dict(camera: Any, detections: Iterable[Any], min_confidence: float | None = None,
                 image_id: str | None = None, views: int | None = None, box_fit: bool | None = None,
                 min_precision: float | None = None) -> dict[str, Any]:
    """The REST request fields; None leaves a field out (the server's default)."""
    body: dict[str, Any] = {"camera": camera_dict(camera), "detections": detection_dicts(detections)}
    if min_confidence is not None:
        body["min_confidence"] = float(min_confidence)
    if min_precision is not None:
        body["min_precision"] = float(min_precision)
    if image_id is not None:
        body["image_id"] = image_id
    if views is not None:
        body["views"] = int(views)
    if box_fit is not None:
        body["box_fit"] = bool(box_fit)
    return body


class HttpPoseClient:
    """REST client. encoding: 'multipart' (image as a part) or 'json' (image_base64)."""

    def __init__(self, url: str = "http://127.0.0.1:8000", token: str | None = None, timeout_s: float = 60.0,
                 verify: bool | str = True) -> None:
        import httpx

        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(base_url=url.rstrip("/"), headers=headers, timeout=timeout_s, verify=verify)

    def __enter__(self) -> HttpPoseClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _post(self, path: str, image: bytes | str | Path, camera: Any, detections: Iterable[Any],
              min_confidence: float | None, image_id: str | None, timeout_ms: float | None, encoding: str,
              views: int | None, box_fit: bool | None, min_precision: float | None = None) -> Any:
        import base64
        import json

        body = request_dict(camera, detections, min_confidence, image_id, views, box_fit, min_precision)
        data = _image_bytes(image)
        headers = {"X-Request-Timeout-Ms": str(timeout_ms)} if timeout_ms is not None else {}
        if encoding == "multipart":
            files = {"image": ("image", data, "application/octet-stream"),
                     "request": (None, json.dumps(body), "application/json")}
            resp = self._http.post(path, files=files, headers=headers)
        elif encoding == "json":
            body["image_base64"] = base64.b64encode(data).decode("ascii")
            resp = self._http.post(path, json=body, headers=headers)
        else:
            raise ValueError(f"encoding must be 'multipart' or 'json', got {encoding!r}")
        return self._check(resp)

    @staticmethod
    def _check(resp: Any) -> Any:
        if resp.status_code == 200:
            return resp
        try:
            err = resp.json()["error"]
            code, message = str(err["code"]), str(err["message"])
        except Exception:
            code, message = "http_error", resp.text[:200]
        retry = resp.headers.get("retry-after")
        raise PoseServiceError(resp.status_code, code, message, float(retry) if retry else None)

    def estimate(self, image: bytes | str | Path, camera: Any, detections: Iterable[Any],
                 min_confidence: float | None = None, image_id: str | None = None,
                 timeout_ms: float | None = None, encoding: str = "multipart", *,
                 views: int | None = None, box_fit: bool | None = None,
                 min_precision: float | None = None) -> dict[str, Any]:
        """POST /v1/poses -> {"poses", "rejected", "timings_ms", "model", "min_confidence", "min_precision",
        "image_id"}. views, box_fit: this request's crop views and box fit; min_precision: the model's
        calibrated per-object thresholds of that precision (not with min_confidence); None: the server's
        defaults."""
        return self._post("/v1/poses", image, camera, detections, min_confidence, image_id, timeout_ms,
                          encoding, views, box_fit, min_precision).json()

    def render(self, image: bytes | str | Path, camera: Any, detections: Iterable[Any],
               min_confidence: float | None = None, timeout_ms: float | None = None,
               encoding: str = "multipart", *, views: int | None = None, box_fit: bool | None = None,
               min_precision: float | None = None) -> bytes:
        """POST /v1/poses/render -> PNG bytes."""
        return self._post("/v1/poses/render", image, camera, detections, min_confidence, None, timeout_ms,
                          encoding, views, box_fit, min_precision).content

    def objects(self) -> list[dict[str, Any]]:
        return self._check(self._http.get("/v1/objects")).json()["objects"]

    def model(self) -> dict[str, Any]:
        return self._check(self._http.get("/v1/model")).json()

    def ready(self) -> bool:
        return self._http.get("/healthz/ready").status_code == 200

    def live(self) -> bool:
        return self._http.get("/healthz/live").status_code == 200


def response_dict(msg: Any) -> dict[str, Any]:
    """EstimatePosesResponse -> the REST answer shape."""
    return {
        "image_id": msg.image_id or None,
        "poses": [{"detection": p.detection, "obj_id": p.obj_id, "detected_obj_id": p.detected_obj_id,
                   "confidence": p.confidence, "detected_confidence": p.detected_confidence, "R": list(p.R),
                   "t": list(p.t), "t_m": list(p.t_m), "quaternion": list(p.quaternion), "threshold": p.threshold,
                   "calibrated_precision": _field(p, "calibrated_precision")} for p in msg.poses],
        "rejected": [{"detection": r.detection, "obj_id": r.obj_id, "detected_obj_id": r.detected_obj_id,
                      "confidence": _field(r, "confidence"), "reason": r.reason, "threshold": _field(r, "threshold"),
                      "calibrated_precision": _field(r, "calibrated_precision")} for r in msg.rejected],
        "timings_ms": dict(msg.timings_ms),
        "model": {k: (getattr(msg.model, k) or None) for k in ("name", "variant", "precision", "weights_sha256")},
        "min_confidence": _field(msg, "min_confidence"),
        "min_precision": _field(msg, "min_precision"),
    }


def _field(msg: Any, name: str) -> Any:
    """An optional field's value, None when unset."""
    return getattr(msg, name) if msg.HasField(name) else None


class GrpcPoseClient:
    """gRPC client of pvit6d.v1.PoseEstimation. TLS when root_certificates is given (PEM bytes);
    mutual TLS with private_key + certificate_chain too."""

    def __init__(self, target: str = "127.0.0.1:50051", token: str | None = None, timeout_s: float = 60.0,
                 root_certificates: bytes | None = None, private_key: bytes | None = None,
                 certificate_chain: bytes | None = None, max_message_bytes: int = 16 * 1024 * 1024,
                 options: Sequence[tuple[str, Any]] = ()) -> None:
        import grpc

        self._grpc = grpc
        self.contract = load_contract()
        opts = [("grpc.max_send_message_length", max_message_bytes),
                ("grpc.max_receive_message_length", max_message_bytes), *options]
        if root_certificates is not None:
            creds = grpc.ssl_channel_credentials(root_certificates, private_key, certificate_chain)
            self._channel = grpc.secure_channel(target, creds, options=opts)
        else:
            self._channel = grpc.insecure_channel(target, options=opts)
        self._metadata = (("authorization", f"Bearer {token}"),) if token else ()
        self.timeout_s = timeout_s
        c = self.contract

        def method(name: str, kind: str, response: Any) -> Any:
            factory = getattr(self._channel, kind)
            return factory(c.method_path(name), request_serializer=lambda m: m.SerializeToString(),
                           response_deserializer=response.FromString)

        self._estimate = method("EstimatePoses", "unary_unary", c.EstimatePosesResponse)
        self._render = method("RenderPoses", "unary_unary", c.RenderPosesResponse)
        self._stream = method("StreamPoses", "stream_stream", c.StreamPosesResponse)
        self._objects = method("ListObjects", "unary_unary", c.ListObjectsResponse)

    def __enter__(self) -> GrpcPoseClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._channel.close()

    def request(self, image: bytes | str | Path, camera: Any, detections: Iterable[Any],
                min_confidence: float | None = None, image_id: str | None = None, *,
                views: int | None = None, box_fit: bool | None = None, min_precision: float | None = None) -> Any:
        """Build an EstimatePosesRequest message (None leaves a field unset: the server's default)."""
        c = self.contract
        cam = camera_dict(camera)
        if "K" in cam:
            K = cam["K"]["values"] if isinstance(cam["K"], dict) else cam["K"]  # {"values": [...]}: as over gRPC
            camera_msg = c.Camera(K=c.Matrix3(values=np.asarray(K, np.float64).reshape(-1).tolist()))
        else:
            camera_msg = c.Camera(**{k: float(cam[k]) for k in ("fx", "fy", "cx", "cy")})
        dets = [c.Detection(obj_id=d["obj_id"], bbox=d["bbox"], **({"score": d["score"]} if "score" in d else {}))
                for d in detection_dicts(detections)]
        kwargs: dict[str, Any] = {}
        if min_confidence is not None:
            kwargs["min_confidence"] = float(min_confidence)
        if min_precision is not None:
            kwargs["min_precision"] = float(min_precision)
        if views is not None:
            kwargs["views"] = int(views)
        if box_fit is not None:
            kwargs["box_fit"] = bool(box_fit)
        return c.EstimatePosesRequest(image=_image_bytes(image), camera=camera_msg, detections=dets,
                                      image_id=image_id or "", **kwargs)

    def _call(self, fn: Any, request: Any, timeout_s: float | None) -> Any:
        try:
            return fn(request, timeout=timeout_s or self.timeout_s, metadata=self._metadata)
        except self._grpc.RpcError as exc:
            raise _grpc_error(exc) from None

    def estimate(self, image: bytes | str | Path, camera: Any, detections: Iterable[Any],
                 min_confidence: float | None = None, image_id: str | None = None,
                 timeout_s: float | None = None, *, views: int | None = None,
                 box_fit: bool | None = None, min_precision: float | None = None) -> dict[str, Any]:
        """EstimatePoses -> the REST answer shape."""
        req = self.request(image, camera, detections, min_confidence, image_id, views=views, box_fit=box_fit,
                           min_precision=min_precision)
        return response_dict(self._call(self._estimate, req, timeout_s))

    def render(self, image: bytes | str | Path, camera: Any, detections: Iterable[Any],
               min_confidence: float | None = None, timeout_s: float | None = None, *, views: int | None = None,
               box_fit: bool | None = None, min_precision: float | None = None) -> tuple[bytes, dict[str, Any]]:
        """RenderPoses -> (PNG bytes, answer)."""
        req = self.request(image, camera, detections, min_confidence, views=views, box_fit=box_fit,
                           min_precision=min_precision)
        resp = self._call(self._render, req, timeout_s)
        return resp.png, response_dict(resp.result)

    def stream(self, requests: Iterable[Any], timeout_s: float | None = None) -> Iterator[dict[str, Any]]:
        """StreamPoses over request messages (see `request`): one answer per frame, in order; a failed
        frame yields {"error": {"code", "message"}, "sequence"}."""
        try:
            for resp in self._stream(iter(requests), timeout=timeout_s or self.timeout_s, metadata=self._metadata):
                if resp.HasField("error"):
                    yield {"sequence": resp.sequence, "error": {"code": resp.error.code, "message": resp.error.message}}
                else:
                    yield {"sequence": resp.sequence, **response_dict(resp.result)}
        except self._grpc.RpcError as exc:
            raise _grpc_error(exc) from None

    def objects(self) -> list[dict[str, Any]]:
        resp = self._call(self._objects, self.contract.ListObjectsRequest(), None)
        return [{"obj_id": o.obj_id, "name": o.name, "diameter": o.diameter, "extent": list(o.extent),
                 "box_min": list(o.box_min), "symmetric": o.symmetric} for o in resp.objects]

    def ready(self, service: str = "") -> bool:
        """grpc.health.v1 Check ('' or 'pvit6d.v1.PoseEstimation': ready; 'liveness': live)."""
        from grpc_health.v1 import health_pb2, health_pb2_grpc

        try:
            resp = health_pb2_grpc.HealthStub(self._channel).Check(
                health_pb2.HealthCheckRequest(service=service), timeout=self.timeout_s)
        except self._grpc.RpcError:
            return False
        return resp.status == health_pb2.HealthCheckResponse.SERVING


def _grpc_error(exc: Any) -> PoseServiceError:
    code = None
    for key, value in (exc.trailing_metadata() or ()) if hasattr(exc, "trailing_metadata") else ():
        if key == ERROR_CODE_METADATA_KEY:
            code = value if isinstance(value, str) else value.decode()
    status = exc.code().name if hasattr(exc, "code") and exc.code() is not None else "UNKNOWN"
    details = exc.details() if hasattr(exc, "details") else str(exc)
    return PoseServiceError(status, code or status.lower(), details or "")
