"""`pvit6d predict`: ask a running service for the poses in one image.

IMAGE --camera fx,fy,cx,cy --detections FILE ([{obj_id, bbox, score?}]), over HTTP
(--url, default http://127.0.0.1:8000) or gRPC (--grpc HOST:PORT); prints the answer as JSON and
with --render OUT.png writes the overlay picture. Exit codes: 0 ok, 1 the service answered an
error (its code on stderr), 2 bad arguments or input files.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from pvit6d.client.pose_client import GrpcPoseClient, HttpPoseClient, PoseServiceError


def add_predict_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("image", help="PNG or JPEG file")
    parser.add_argument("--camera", required=True, help="fx,fy,cx,cy in pixels")
    parser.add_argument("--detections", required=True, help="JSON file: [{obj_id, bbox [x, y, w, h], score?}]")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--url", default=None, help="REST base URL (default http://127.0.0.1:8000)")
    where.add_argument("--grpc", default=None, metavar="TARGET", help="gRPC HOST:PORT instead of REST")
    parser.add_argument("--render", default=None, metavar="OUT.png", help="also write the overlay picture")
    thresholds = parser.add_mutually_exclusive_group()
    thresholds.add_argument("--min-confidence", type=float, default=None,
                            help="one threshold for every object, for this request")
    thresholds.add_argument("--min-precision", type=float, default=None,
                            help="the model's calibrated per-object thresholds of this precision (one it carries, "
                            "e.g. 0.9), for this request")
    parser.add_argument("--views", type=int, default=None, help="crop views per detection for this request "
                        "(1, 3, 5 or 9; default: the server's)")
    parser.add_argument("--box-fit", default=None, choices=("true", "false"),
                        help="box fit for this request (default: the server's)")
    parser.add_argument("--token", default=None, help="bearer token (default: $PVIT6D_API_TOKEN)")
    parser.add_argument("--grpc-ca", default=None, metavar="PEM", help="CA certificate: use TLS for --grpc")
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds (default 60)")


def parse_camera(text: str) -> tuple[float, float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--camera must be fx,fy,cx,cy (four numbers), got {text!r}") from None
    if len(values) != 4:
        raise ValueError(f"--camera must be fx,fy,cx,cy (four numbers), got {len(values)} values")
    return values  # type: ignore[return-value]


def run_predict(args: argparse.Namespace) -> int:
    import httpx

    from pvit6d.data.detections import load_detections_list

    try:
        camera = parse_camera(args.camera)
        detections = load_detections_list(args.detections)
        image = Path(args.image)
        if not image.is_file():
            raise FileNotFoundError(f"image not found: {image}")
    except (ValueError, FileNotFoundError) as exc:
        print(f"pvit6d predict: {exc}", file=sys.stderr)
        return 2
    token = args.token or os.environ.get("PVIT6D_API_TOKEN") or None
    options = {"views": args.views, "box_fit": None if args.box_fit is None else args.box_fit == "true",
               "min_precision": args.min_precision}
    try:
        if args.grpc:
            ca = Path(args.grpc_ca).read_bytes() if args.grpc_ca else None
            with GrpcPoseClient(args.grpc, token=token, timeout_s=args.timeout, root_certificates=ca) as client:
                if args.render:
                    png, answer = client.render(image, camera, detections, args.min_confidence, **options)
                    Path(args.render).write_bytes(png)
                else:
                    answer = client.estimate(image, camera, detections, args.min_confidence, **options)
        else:
            url = args.url or "http://127.0.0.1:8000"
            with HttpPoseClient(url, token=token, timeout_s=args.timeout) as client:
                answer = client.estimate(image, camera, detections, args.min_confidence, **options)
                if args.render:
                    png = client.render(image, camera, detections, args.min_confidence, **options)
                    Path(args.render).write_bytes(png)
    except PoseServiceError as exc:
        print(f"pvit6d predict: the service answered {exc.status} {exc.code}: {exc.message}", file=sys.stderr)
        return 1
    except (OSError, httpx.TransportError) as exc:
        print(f"pvit6d predict: cannot reach the service: {exc}", file=sys.stderr)
        return 1
    json.dump(answer, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0
