"""The peer of the service benchmark: the same PoseEstimator served by LitServe with its own dynamic
batching, behind LitServe's HTTP API, accepting the service's JSON request (image_base64, camera,
detections) at POST /predict.

How LitServe's request batching maps onto the service's RoI batching: LitServe batches requests,
the service batches RoIs. Here one LitServe request is one image with its detections; LitServe
collects up to `max_batch_size = max_batch_rois` requests, waiting at most `batch_timeout = max_wait`;
its batch is the concatenation of those requests' RoIs, run in forward passes of at most
max_batch_rois RoIs (the same device batch limit as the service), and the poses are split back per
request. Decoding and cropping run in LitServe's worker (`decode_request`), as LitServe intends.

    python bench/litserve_peer.py --checkpoint DIR --port 8100 --max-batch-rois 32 --max-wait-ms 5
"""

from __future__ import annotations

import argparse
import base64
import logging
from pathlib import Path
from typing import Any

import cv2
import litserve as ls
import numpy as np
import torch

from pvit6d.inference import Detection, InvalidInputError, PoseEstimator


class PoseAPI(ls.LitAPI):
    """One request: {"image_base64", "camera": {fx, fy, cx, cy}, "detections": [{obj_id, bbox}]}."""

    def __init__(self, checkpoint: Path | None, device: str, precision: str, threads: int, max_batch_rois: int,
                 max_wait_ms: float) -> None:
        super().__init__(max_batch_size=max_batch_rois, batch_timeout=max_wait_ms / 1000.0)
        self.checkpoint, self.device_name, self.precision = checkpoint, device, precision
        self.threads, self.max_batch_rois = threads, max_batch_rois

    def setup(self, device: str) -> None:
        if self.threads:
            torch.set_num_threads(self.threads)
        cv2.setNumThreads(1)
        self.est = PoseEstimator.from_checkpoint(self.checkpoint, device=self.device_name, precision=self.precision)
        self.est.warmup((1, 8, self.max_batch_rois))

    # no annotations on decode_request's `request` and encode_response's return: LitServe builds its
    # FastAPI endpoint from them (none: the raw JSON body)
    def decode_request(self, request):
        data = base64.b64decode(request["image_base64"])
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        if bgr is None:
            raise ls.HTTPException(400, "the image could not be decoded")
        cam = request["camera"]
        K = np.array([[cam["fx"], 0.0, cam["cx"]], [0.0, cam["fy"], cam["cy"]], [0.0, 0.0, 1.0]])
        dets = [Detection(int(d["obj_id"]), tuple(float(v) for v in d["bbox"])) for d in request["detections"]]
        try:
            return self.est.prepare(np.ascontiguousarray(bgr[:, :, ::-1]), K, dets)
        except InvalidInputError as exc:
            raise ls.HTTPException(400, str(exc)) from None

    def batch(self, inputs: list[tuple[list[Any], list[Any]]]) -> list[tuple[list[Any], list[Any]]]:
        return inputs

    def predict(self, inputs: list[tuple[list[Any], list[Any]]]) -> list[tuple[list[Any], list[Any]]]:
        rois = [r for req_rois, _ in inputs for r in req_rois]
        estimates = []
        for i in range(0, len(rois), self.max_batch_rois):
            estimates.extend(self.est.predict(rois[i:i + self.max_batch_rois]))
        out, k = [], 0
        for req_rois, rejected in inputs:
            out.append((estimates[k:k + len(req_rois)], rejected))
            k += len(req_rois)
        return out

    def unbatch(self, output: list[Any]) -> list[Any]:
        return output

    def encode_response(self, output):
        estimates, rejected = output
        return {"poses": [{"detection": e.detection, "obj_id": e.obj_id, "confidence": e.confidence,
                           "R": np.asarray(e.R).reshape(-1).tolist(), "t": np.asarray(e.t).tolist(),
                           "quaternion": np.asarray(e.quaternion).tolist()} for e in estimates],
                "rejected": [{"detection": r.detection, "obj_id": r.obj_id, "reason": r.reason} for r in rejected]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, default=None)
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--precision", default="auto")
    parser.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    parser.add_argument("--max-batch-rois", type=int, default=32)
    parser.add_argument("--max-wait-ms", type=float, default=5.0)
    args = parser.parse_args(argv)
    logging.getLogger("litserve").setLevel(logging.WARNING)
    api = PoseAPI(args.checkpoint, args.device, args.precision, args.threads, args.max_batch_rois, args.max_wait_ms)
    accelerator = "cuda" if args.device.startswith("cuda") else "cpu"
    server = ls.LitServer(api, accelerator=accelerator, devices=1, workers_per_device=1, timeout=120)
    server.run(host="127.0.0.1", port=args.port, num_api_servers=1, log_level="warning", generate_client_file=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
