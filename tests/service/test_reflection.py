"""Server reflection answers under both names, grpc.reflection.v1 and v1alpha.

The v1 client here is built from the v1 protocol's own messages, written out below from
grpc/reflection/v1/reflection.proto (the parts a client such as grpcurl uses), so the test does not
lean on the server's trick of answering v1 with the v1alpha classes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import grpc
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from grpc_tools import protoc

V1_PROTO = """
syntax = "proto3";
package grpc.reflection.v1;
service ServerReflection {
  rpc ServerReflectionInfo(stream ServerReflectionRequest) returns (stream ServerReflectionResponse);
}
message ServerReflectionRequest {
  string host = 1;
  oneof message_request {
    string file_by_filename = 3;
    string file_containing_symbol = 4;
    string all_extension_numbers_of_type = 6;
    string list_services = 7;
  }
}
message ServerReflectionResponse {
  string valid_host = 1;
  ServerReflectionRequest original_request = 2;
  oneof message_response {
    FileDescriptorResponse file_descriptor_response = 4;
    ListServiceResponse list_services_response = 6;
    ErrorResponse error_response = 7;
  }
}
message FileDescriptorResponse { repeated bytes file_descriptor_proto = 1; }
message ListServiceResponse { repeated ServiceResponse service = 1; }
message ServiceResponse { string name = 1; }
message ErrorResponse { int32 error_code = 1; string error_message = 2; }
"""


def reflection_messages(tmp: Path, version: str) -> tuple[Any, Any]:
    """(request class, response class) of grpc.reflection.<version>, compiled from V1_PROTO in its own pool."""
    source = tmp / "reflection.proto"
    source.write_text(V1_PROTO.replace("grpc.reflection.v1;", f"grpc.reflection.{version};"))
    out = tmp / "set.pb"
    assert protoc.main(["protoc", f"-I{tmp}", f"--descriptor_set_out={out}", str(source)]) == 0
    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(out.read_bytes()).file:
        pool.Add(f)
    return tuple(message_factory.GetMessageClass(pool.FindMessageTypeByName(f"grpc.reflection.{version}.{name}"))
                 for name in ("ServerReflectionRequest", "ServerReflectionResponse"))


@pytest.mark.parametrize("version", ["v1", "v1alpha"])
def test_reflection_lists_and_describes_the_services(server, tmp_path, version):
    request_cls, response_cls = reflection_messages(tmp_path, version)
    with grpc.insecure_channel(server.grpc_target) as channel:
        call = channel.stream_stream(f"/grpc.reflection.{version}.ServerReflection/ServerReflectionInfo",
                                     request_serializer=lambda m: m.SerializeToString(),
                                     response_deserializer=response_cls.FromString)
        listed, described, missing = call(iter([
            request_cls(list_services=""),
            request_cls(file_containing_symbol="pvit6d.v1.PoseEstimation"),
            request_cls(file_containing_symbol="pvit6d.v1.NoSuchService"),
        ]), timeout=10)
    names = {s.name for s in listed.list_services_response.service}
    assert {"pvit6d.v1.PoseEstimation", "grpc.health.v1.Health", "grpc.reflection.v1.ServerReflection",
            "grpc.reflection.v1alpha.ServerReflection"} <= names
    files = [descriptor_pb2.FileDescriptorProto.FromString(b)
             for b in described.file_descriptor_response.file_descriptor_proto]
    service = next(s for f in files if f.package == "pvit6d.v1" for s in f.service)
    assert {m.name for m in service.method} == {"EstimatePoses", "StreamPoses", "RenderPoses", "ListObjects"}
    assert missing.WhichOneof("message_response") == "error_response"
    assert missing.error_response.error_code == grpc.StatusCode.NOT_FOUND.value[0]


def test_reflection_describes_its_v1_service(server, tmp_path):
    request_cls, response_cls = reflection_messages(tmp_path, "v1")
    with grpc.insecure_channel(server.grpc_target) as channel:
        call = channel.stream_stream("/grpc.reflection.v1.ServerReflection/ServerReflectionInfo",
                                     request_serializer=lambda m: m.SerializeToString(),
                                     response_deserializer=response_cls.FromString)
        (answer,) = call(iter([request_cls(file_containing_symbol="grpc.reflection.v1.ServerReflection")]),
                         timeout=10)
    (file,) = [descriptor_pb2.FileDescriptorProto.FromString(b)
               for b in answer.file_descriptor_response.file_descriptor_proto]
    assert file.name == "grpc/reflection/v1/reflection.proto" and file.package == "grpc.reflection.v1"
    method = file.service[0].method[0]
    assert (method.input_type, method.output_type) == (".grpc.reflection.v1.ServerReflectionRequest",
                                                       ".grpc.reflection.v1.ServerReflectionResponse")
