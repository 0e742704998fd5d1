"""The manifest of an *agent pack*: a vehicle's own fusion layer and decoder (no torch).

A group pack (:mod:`.manifest`) carries what a vehicle needs to talk in a
collaboration group; the agent pack carries what it does with what it hears:
its fusion layer U and decoder D, as one ONNX graph, for one scene (its I/O as
:data:`stamp_deploy.pack.io.AGENT` describes it)::

    manifest.json              this schema, ``"kind": "agent"``
    fusion_decoder.onnx        input ``features`` (agents, C, H, W), already in the
                               ego's frame, ego first, absent agents left out
                               -> the head's raw outputs (batch 1)
    golden.safetensors         real inputs and torch outputs from the test split

The number of agents is the graph's dynamic leading axis (1 = the ego alone).
Post-processing (peak picking, rotated NMS, argmax) stays with the caller,
who owns the decision thresholds.
"""

from __future__ import annotations

import json
from typing import Literal

from pydantic import Field, model_validator

from .io import AGENT, AGENT_INPUT, AGENT_MODEL
from .manifest import AgentIdentity, Golden, PackName, TensorInfo, _Strict, check_file_entries

__all__ = ["AGENT_MODEL", "AGENT_INPUT", "DecoderEntry", "AgentManifest"]

_IO = AGENT.model("fusion_decoder")


class DecoderEntry(_Strict):
    file: str
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    size_bytes: int = Field(gt=0)
    opset: int = Field(ge=17)
    input: TensorInfo  # [-1, C, H, W]: -1 is the number of agents
    outputs: list[TensorInfo] = Field(min_length=1)
    max_agents: int = Field(gt=0)
    num_parameters: int = Field(ge=0)


class AgentManifest(_Strict):
    schema_version: Literal[1]
    kind: Literal["agent"]
    name: PackName
    created: str
    agent: AgentIdentity
    model: DecoderEntry
    files: dict[str, str]  # relative path -> sha256
    golden: Golden
    parity: dict  # what the export measured (onnxruntime against torch on the golden samples)
    tools: dict[str, str]

    @model_validator(mode="after")
    def _consistent(self) -> "AgentManifest":
        check_file_entries(self.files)  # the same path rules as a group pack
        m = self.model
        if self.files.get(m.file) != m.sha256:
            raise ValueError(f"model: file {m.file!r} is not listed in files with the same sha256")
        want = _IO.input
        if m.input.name != want.name or m.input.shape[0] != -1:
            raise ValueError(
                f"model: input must be {want.name!r} with a dynamic agent axis, got {m.input.name!r} {m.input.shape}"
            )
        if m.max_agents > _IO.input.dynamic_axes[0].max:
            raise ValueError(
                f"model: max_agents {m.max_agents} exceeds the {want.dynamic_axes[0].name} axis bound "
                f"{want.dynamic_axes[0].max}"
            )
        spec = self.agent.feature_spec
        if m.input.shape[1:] != [spec.channels, spec.height, spec.width]:
            raise ValueError(
                f"model: input shape {m.input.shape} does not match the agent's FeatureSpec "
                f"{spec.channels}x{spec.height}x{spec.width}"
            )
        if len({o.name for o in m.outputs}) != len(m.outputs):
            raise ValueError("model: output names must be distinct")
        for t, allowed in ((m.input, want.dtypes), *((o, _IO.outputs[0].dtypes) for o in m.outputs)):
            if t.dtype not in allowed:
                raise ValueError(f"model: {t.name} dtype {t.dtype!r}, expected one of {', '.join(allowed)}")
        if self.golden.file not in self.files:
            raise ValueError(f"{self.golden.file!r} is not listed in files")
        return self

    def to_json(self) -> str:
        return json.dumps(self.model_dump(mode="json"), indent=2) + "\n"
