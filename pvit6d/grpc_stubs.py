"""gRPC message classes and method paths, generated from protos/pvit6d/v1/pose_service.proto at run time.

Nothing generated is committed or edited by hand: `load_contract()` runs grpc_tools.protoc on the
.proto (into a temporary directory, as a descriptor set; $TMPDIR must be writable), adds the file
to protobuf's default descriptor pool (so server reflection can serve it) and builds the message
classes from it. Both the server (service/grpc_server.py) and the client (pvit6d/client/) use it.

The .proto is looked up in $PVIT6D_PROTOS_DIR, then in the `protos/` folder next to the `pvit6d`
package (the source tree, and installed wheels that ship protos/ beside the packages).
"""

from __future__ import annotations

import os
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

PROTO_FILE = "pvit6d/v1/pose_service.proto"
PACKAGE = "pvit6d.v1"
SERVICE = f"{PACKAGE}.PoseEstimation"
MESSAGES = (
    "Pinhole", "Matrix3", "Camera", "Detection", "EstimatePosesRequest", "Pose", "RejectedDetection",
    "ModelSummary", "EstimatePosesResponse", "Error", "StreamPosesResponse", "RenderPosesResponse",
    "ListObjectsRequest", "ObjectInfo", "ListObjectsResponse",
)
METHODS = {  # name -> (request streaming, response streaming, request type, response type)
    "EstimatePoses": (False, False, "EstimatePosesRequest", "EstimatePosesResponse"),
    "StreamPoses": (True, True, "EstimatePosesRequest", "StreamPosesResponse"),
    "RenderPoses": (False, False, "EstimatePosesRequest", "RenderPosesResponse"),
    "ListObjects": (False, False, "ListObjectsRequest", "ListObjectsResponse"),
}

ERROR_CODE_METADATA_KEY = "pvit6d-error-code"  # trailing metadata of a gRPC error: its stable code


class ProtoContractError(RuntimeError):
    """The .proto could not be found or compiled."""


@dataclass(frozen=True)
class Contract:
    """Message classes by name (`contract.EstimatePosesRequest`), method paths, the proto's location."""

    messages: dict[str, Any]
    proto_path: Path

    def __getattr__(self, name: str) -> Any:
        try:
            return self.messages[name]
        except KeyError:
            raise AttributeError(f"no message {name!r} in {PROTO_FILE}") from None

    @staticmethod
    def method_path(method: str) -> str:
        """'/pvit6d.v1.PoseEstimation/EstimatePoses' for 'EstimatePoses'."""
        if method not in METHODS:
            raise KeyError(f"unknown method {method!r}; {SERVICE} has {sorted(METHODS)}")
        return f"/{SERVICE}/{method}"


_lock = threading.Lock()
_contract: Contract | None = None


def protos_dir() -> Path:
    """The folder holding pvit6d/v1/pose_service.proto."""
    candidates = []
    if os.environ.get("PVIT6D_PROTOS_DIR"):
        candidates.append(Path(os.environ["PVIT6D_PROTOS_DIR"]))
    candidates.append(Path(__file__).resolve().parent.parent / "protos")
    for c in candidates:
        if (c / PROTO_FILE).is_file():
            return c
    raise ProtoContractError(f"{PROTO_FILE} not found in {[str(c) for c in candidates]} "
                             "(set PVIT6D_PROTOS_DIR to the folder holding it)")


def _compile(root: Path) -> bytes:
    """Serialized FileDescriptorSet of the proto and its imports."""
    from grpc_tools import protoc

    include = Path(protoc.__file__).resolve().parent / "_proto"  # well-known types
    with tempfile.TemporaryDirectory(prefix="pvit6d-proto-") as tmp:
        out = Path(tmp) / "descriptor_set.pb"
        rc = protoc.main(["protoc", f"-I{root}", f"-I{include}", "--include_imports",
                          f"--descriptor_set_out={out}", str(root / PROTO_FILE)])
        if rc != 0 or not out.is_file():
            raise ProtoContractError(f"protoc failed (exit {rc}) on {root / PROTO_FILE}")
        return out.read_bytes()


def load_contract() -> Contract:
    """Compile (once per process) and return the contract."""
    global _contract
    with _lock:
        if _contract is not None:
            return _contract
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

        root = protos_dir()
        files = descriptor_pb2.FileDescriptorSet.FromString(_compile(root))
        pool = descriptor_pool.Default()
        for f in files.file:
            try:
                existing = pool.FindFileByName(f.name)
            except KeyError:
                existing = None
            if existing is None:
                pool.Add(f)
        messages = {name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{PACKAGE}.{name}"))
                    for name in MESSAGES}
        _contract = Contract(messages, root / PROTO_FILE)
        return _contract
