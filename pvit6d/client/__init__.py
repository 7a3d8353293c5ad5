"""The Python client of the pose service, over HTTP (httpx) or gRPC, and the `pvit6d predict` command.

    from pvit6d.client import HttpPoseClient, GrpcPoseClient, PoseServiceError

    pose_client  the two clients (both return the REST answer shape) and PoseServiceError
    predict      `pvit6d predict`: one image's poses from a running service, as JSON and an overlay

The gRPC contract they speak is `pvit6d.grpc_stubs`, shared with the server.
"""

from __future__ import annotations

from pvit6d.client.pose_client import GrpcPoseClient, HttpPoseClient, PoseServiceError

__all__ = ["GrpcPoseClient", "HttpPoseClient", "PoseServiceError"]
