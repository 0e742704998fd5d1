"""The messages of Triton's ``inference.GRPCInferenceService`` that KServe's gRPC proto lacks or lays out otherwise.

Stock ``tritonclient.grpc`` clients speak Triton's ``grpc_service.proto``;
KServe's ``grpc_predict_v2.proto`` has the same messages for health, metadata
and inference, but no ``RepositoryIndex``, and its ``RepositoryModelLoad`` and
``RepositoryModelUnload`` requests carry the model name in field 1, where
Triton's carry ``repository_name`` (Triton's ``model_name`` is field 2). The
messages here follow Triton's field numbers (its protocol's model repository
extension), with two choices of this server:

- a load or unload request's ``parameters`` (Triton's map of
  ``ModelRepositoryParameter``) are read as a map of encoded bytes: the server
  reads only their names;
- the load and unload answers carry KServe's fields (``model_name`` and
  ``isLoaded``/``isUnloaded``, fields 1 and 2); Triton's answers are empty, so
  a Triton client reads them as Triton's.

``ModelConfig`` and ``ModelStatistics`` requests are declared (name, version)
so that the server can answer them with a status that says what to use
instead; their answers are never sent.

The messages live in a descriptor pool of their own: kserve registers the
``inference.*`` messages of its proto in protobuf's default pool, and these
must neither clash with them nor change them.
"""

from __future__ import annotations

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, text_format

__all__ = ["METHODS", "SERVICE", "message"]

SERVICE = "inference.GRPCInferenceService"

_PROTO = """
name: "stamp_deploy/serve/triton_messages.proto"
package: "inference"
syntax: "proto3"
message_type {
  name: "RepositoryIndexRequest"
  field { name: "repository_name" number: 1 type: TYPE_STRING label: LABEL_OPTIONAL }
  field { name: "ready" number: 2 type: TYPE_BOOL label: LABEL_OPTIONAL }
}
message_type {
  name: "RepositoryIndexResponse"
  nested_type {
    name: "ModelIndex"
    field { name: "name" number: 1 type: TYPE_STRING label: LABEL_OPTIONAL }
    field { name: "version" number: 2 type: TYPE_STRING label: LABEL_OPTIONAL }
    field { name: "state" number: 3 type: TYPE_STRING label: LABEL_OPTIONAL }
    field { name: "reason" number: 4 type: TYPE_STRING label: LABEL_OPTIONAL }
  }
  field { name: "models" number: 1 type: TYPE_MESSAGE label: LABEL_REPEATED
          type_name: ".inference.RepositoryIndexResponse.ModelIndex" }
}
%(requests)s
message_type {
  name: "RepositoryModelLoadResponse"
  field { name: "model_name" number: 1 type: TYPE_STRING label: LABEL_OPTIONAL }
  field { name: "isLoaded" number: 2 type: TYPE_BOOL label: LABEL_OPTIONAL }
}
message_type {
  name: "RepositoryModelUnloadResponse"
  field { name: "model_name" number: 1 type: TYPE_STRING label: LABEL_OPTIONAL }
  field { name: "isUnloaded" number: 2 type: TYPE_BOOL label: LABEL_OPTIONAL }
}
message_type {
  name: "ModelConfigRequest"
  field { name: "name" number: 1 type: TYPE_STRING label: LABEL_OPTIONAL }
  field { name: "version" number: 2 type: TYPE_STRING label: LABEL_OPTIONAL }
}
message_type {
  name: "ModelStatisticsRequest"
  field { name: "name" number: 1 type: TYPE_STRING label: LABEL_OPTIONAL }
  field { name: "version" number: 2 type: TYPE_STRING label: LABEL_OPTIONAL }
}
message_type { name: "Unanswered" }
service {
  name: "GRPCInferenceService"
  method { name: "RepositoryIndex" input_type: ".inference.RepositoryIndexRequest"
           output_type: ".inference.RepositoryIndexResponse" }
  method { name: "RepositoryModelLoad" input_type: ".inference.RepositoryModelLoadRequest"
           output_type: ".inference.RepositoryModelLoadResponse" }
  method { name: "RepositoryModelUnload" input_type: ".inference.RepositoryModelUnloadRequest"
           output_type: ".inference.RepositoryModelUnloadResponse" }
  method { name: "ModelConfig" input_type: ".inference.ModelConfigRequest" output_type: ".inference.Unanswered" }
  method { name: "ModelStatistics" input_type: ".inference.ModelStatisticsRequest"
           output_type: ".inference.Unanswered" }
}
"""

# Triton's load and unload requests: repository_name = 1, model_name = 2, map<string, parameter> parameters = 3
_REQUEST = """
message_type {
  name: "%(name)s"
  field { name: "repository_name" number: 1 type: TYPE_STRING label: LABEL_OPTIONAL }
  field { name: "model_name" number: 2 type: TYPE_STRING label: LABEL_OPTIONAL }
  field { name: "parameters" number: 3 type: TYPE_MESSAGE label: LABEL_REPEATED
          type_name: ".inference.%(name)s.ParametersEntry" }
  nested_type {
    name: "ParametersEntry"
    options { map_entry: true }
    field { name: "key" number: 1 type: TYPE_STRING label: LABEL_OPTIONAL }
    field { name: "value" number: 2 type: TYPE_BYTES label: LABEL_OPTIONAL }
  }
}
"""


def _pool() -> descriptor_pool.DescriptorPool:
    requests = "".join(_REQUEST % {"name": n} for n in ("RepositoryModelLoadRequest", "RepositoryModelUnloadRequest"))
    file = text_format.Parse(_PROTO % {"requests": requests}, descriptor_pb2.FileDescriptorProto())
    pool = descriptor_pool.DescriptorPool()
    pool.Add(file)
    return pool


_POOL = _pool()
METHODS = _POOL.FindServiceByName(SERVICE).methods  # the methods this server answers with these messages


def message(name: str) -> type:
    """The message class ``inference.<name>`` of this module."""
    return message_factory.GetMessageClass(_POOL.FindMessageTypeByName(f"inference.{name}"))
