"""The pack manifest: the contract between a pack and whoever loads it (no torch).

A pack is a folder (its models' I/O as :data:`stamp_deploy.pack.io.PAIR` describes it)::

    manifest.json            this schema (validated on write and on every load)
    adapter.onnx             input ``local_bev``    -> output ``protocol_bev``
    reverter.onnx            input ``protocol_bev`` -> output ``local_bev``
    reverter_warp.onnx       inputs ``protocol_bev``, ``theta`` -> ``local_bev`` in the receiver's frame
    adapter.fp16.onnx        optional fp16 twins (fp16 weights, fp32 I/O)
    reverter.fp16.onnx
    adapter.int8.onnx        optional int8 twins (QDQ, per-channel int8 weights, uint8 activations; fp32 I/O)
    reverter.int8.onnx       (and reverter_warp.fp16.onnx, reverter_warp.int8.onnx with them)
    golden.safetensors       real input/output pairs from the test split
    source/pair.safetensors  the fitted pair's weights, for torch/ONNX parity checks
    triton/...               optional Triton model repository layout
    pack.sig                 optional signature (OpenSSF model signing) over all of the above

Every file but ``manifest.json`` and ``pack.sig`` is listed with its sha256 in
``files``; a loader refuses anything unlisted, missing or changed. Shapes use
``-1`` for the batch axis when it is dynamic.

Schema version 2 lists every model's ``inputs`` (version 1 had one ``input``
per model and no ``reverter_warp``; such packs are refused with the advice to
export them again).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Annotated, Literal, Optional

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from ..spec import FeatureSpec, validation_message
from .guard_profile import GuardProfile
from .io import MANIFEST_DTYPES, PAIR, PRECISIONS

__all__ = [
    "SCHEMA_VERSION",
    "MANIFEST",
    "SIGNATURE",
    "PackError",
    "TensorInfo",
    "ModelEntry",
    "Manifest",
    "load_manifest",
    "manifest_json_schema",
    "PACK_NAME",
    "pack_kind",
    "read_manifest_json",
]

SCHEMA_VERSION = 2
MANIFEST = "manifest.json"
SIGNATURE = "pack.sig"
MAX_MANIFEST_BYTES = 1 << 20
PACK_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,127}$")


def _pack_name(v: str) -> str:
    if not PACK_NAME.match(v):
        raise ValueError(f"pack name {v!r}: use letters, digits, '_', '.', '-' (at most 128)")
    return v


PackName = Annotated[str, AfterValidator(_pack_name)]  # the name field of every manifest kind
ROLES = PAIR.roles
_PAIR_KEYS = {key: (role, twin and twin.key) for key, role, twin in PAIR.keys()}  # model key -> (role, twin)


class PackError(ValueError):
    """A pack is broken, hostile or does not match what the loader expects."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class TensorInfo(_Strict):
    name: str
    dtype: Literal[MANIFEST_DTYPES]
    shape: list[int]  # -1: dynamic batch axis

    @field_validator("shape")
    @classmethod
    def _shape(cls, v: list[int]) -> list[int]:
        if len(v) < 2 or any(d == 0 or d < -1 for d in v) or any(d == -1 for d in v[1:]):
            raise ValueError(
                f"expected [batch, ...] (e.g. [batch, C, H, W]) with batch -1 (dynamic) or > 0 and "
                f"the other sizes > 0, got {v}"
            )
        return v


class ModelEntry(_Strict):
    file: str
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    size_bytes: int = Field(gt=0)
    opset: int = Field(ge=17)
    # fp16-weights: fp16 initializers cast to fp32; I/O and compute fp32. int8-qdq: onnxruntime static
    # quantization (QuantizeLinear/DequantizeLinear around int8 operators); I/O fp32
    precision: Literal[PRECISIONS]
    inputs: list[TensorInfo] = Field(min_length=1)
    output: TensorInfo
    input_spec: FeatureSpec
    output_spec: FeatureSpec
    num_parameters: int = Field(ge=0)

    @property
    def input(self) -> TensorInfo:
        """The first input: the feature map."""
        return self.inputs[0]


class Identity(_Strict):
    name: str
    id: str
    version: str
    weights_sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    feature_spec: FeatureSpec


class AgentIdentity(_Strict):
    ref: str
    model_sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    feature_spec: FeatureSpec
    task: Optional[str] = None
    main_metric: str


class Golden(_Strict):
    file: str
    samples: int = Field(gt=0)
    split: str


class Source(_Strict):
    file: str
    pair: dict  # AdapterReverterPair.config()


def _check_io(key: str, m: "ModelEntry", io) -> None:
    """A model entry's tensors against its role's I/O description (names, dtypes, fixed sizes)."""
    want = ([t.name for t in io.inputs], io.output.name)
    if ([t.name for t in m.inputs], m.output.name) != want:
        raise ValueError(f"models.{key}: inputs/output must be named {', '.join(want[0])} -> {want[1]}")
    for side, t, d in [
        *((f"input {t.name}", t, d) for t, d in zip(m.inputs, io.inputs)),
        ("output", m.output, io.output),
    ]:
        if t.dtype not in d.dtypes:
            raise ValueError(f"models.{key}: {side} dtype {t.dtype!r}, expected one of {', '.join(d.dtypes)}")
        if d.dims is not None and tuple(t.shape[1:]) != d.dims:
            raise ValueError(f"models.{key}: {side} shape {t.shape}, expected [batch, {', '.join(map(str, d.dims))}]")


MAX_NAME_BYTES = 255  # of one path component: what every common file system takes (NAME_MAX)
MAX_PATH_BYTES = 1024


def check_file_entries(v: dict[str, str]) -> dict[str, str]:
    """``files`` of a manifest: relative paths inside the pack, each with a sha256; names any file system takes
    (printable, each component at most :data:`MAX_NAME_BYTES` bytes of UTF-8), so that opening one cannot fail for
    its name."""
    for path, digest in v.items():
        p = Path(path)
        if p.is_absolute() or ".." in p.parts or "\\" in path or path in (MANIFEST, SIGNATURE) or not path:
            raise ValueError(f"file entry {path!r}: must be a relative path inside the pack")
        if (
            not path.isprintable()
            or len(path.encode("utf-8", "surrogatepass")) > MAX_PATH_BYTES
            or any(len(part.encode("utf-8", "surrogatepass")) > MAX_NAME_BYTES for part in p.parts)
        ):
            raise ValueError(
                f"file entry {path[:60]!r}{'...' if len(path) > 60 else ''}: a file name must be "
                f"printable, each part at most {MAX_NAME_BYTES} bytes and the path {MAX_PATH_BYTES}"
            )
        if not re.fullmatch(r"[0-9a-f]{64}", digest):
            raise ValueError(f"file entry {path!r}: sha256 {digest!r} is not 64 hex digits")
    return v


class Manifest(_Strict):
    schema_version: Literal[2]
    name: PackName
    group: str
    created: str
    protocol: Identity
    agent: AgentIdentity
    models: dict[str, ModelEntry]
    files: dict[str, str]  # relative path -> sha256
    golden: Golden
    source: Source
    num_parameters: dict[str, int]
    fit: dict  # recipe, validation measures and wall times from fit.json
    fp16: Optional[dict] = None  # how the twins were made and what they measured
    int8: Optional[dict] = None  # quantization recipe, calibration data, task metric against fp32
    guard: Optional[GuardProfile] = None  # the guard's profile of the group's clean traffic, measured at export
    tools: dict[str, str]

    @field_validator("files")
    @classmethod
    def _files(cls, v: dict[str, str]) -> dict[str, str]:
        return check_file_entries(v)

    @model_validator(mode="after")
    def _consistent(self) -> "Manifest":
        for role in ROLES:
            if role not in self.models:
                raise ValueError(f"models: missing {role!r}")
        for key, m in self.models.items():
            if key not in _PAIR_KEYS:
                raise ValueError(
                    f"models: unknown entry {key!r} (expected {', '.join(ROLES)} and their "
                    f"{'/'.join('.' + t.key for t in PAIR.twins)} twins)"
                )
            role, twin = _PAIR_KEYS[key]
            if m.precision != PAIR.precision(twin):
                raise ValueError(f"models.{key}: precision {m.precision!r}, expected {PAIR.precision(twin)!r}")
            if self.files.get(m.file) != m.sha256:
                raise ValueError(f"models.{key}: file {m.file!r} is not listed in files with the same sha256")
            _check_io(key, m, PAIR.model(role))
        for twin in PAIR.twins:
            have = [role for role in ROLES if PAIR.key(role, twin.key) in self.models]
            if have and len(have) != len(ROLES):
                raise ValueError(
                    f"models: {twin.key} twins of {', '.join(have)} only; a pack holds the {twin.key} twin "
                    f"of every model ({', '.join(ROLES)}) or of none"
                )
        for f in (self.golden.file, self.source.file):
            if f not in self.files:
                raise ValueError(f"{f!r} is not listed in files")
        return self

    def to_json(self) -> str:
        return json.dumps(self.model_dump(mode="json"), indent=2) + "\n"


def manifest_json_schema() -> dict:
    """The JSON Schema of ``manifest.json`` (for tools outside Python)."""
    return Manifest.model_json_schema()


class _NotStrict(ValueError):
    """JSON that parses but that a manifest may not be: a duplicate key (which of the two counts is a reader's
    guess) or a NaN/Infinity literal (not JSON)."""


def _unique_keys(pairs: list) -> dict:
    out = {}
    for key, value in pairs:
        if key in out:
            raise _NotStrict(f"duplicate key {key[:60]!r} in a JSON object")
        out[key] = value
    return out


def _no_constant(name: str):
    raise _NotStrict(f"{name} is not a JSON number")


def read_manifest_json(pack_dir: str | Path) -> dict:
    """``manifest.json`` as a dict, bounded and checked to be a JSON object of this schema version."""
    path = Path(pack_dir) / MANIFEST
    if not path.is_file() or path.is_symlink():
        raise PackError(f"{path}: missing (not a pack folder?)")
    if path.stat().st_size > MAX_MANIFEST_BYTES:
        raise PackError(f"{path}: {path.stat().st_size} bytes, over the {MAX_MANIFEST_BYTES} byte limit")
    try:
        data = json.loads(path.read_bytes(), object_pairs_hook=_unique_keys, parse_constant=_no_constant)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PackError(f"{path}: not JSON ({exc})") from None
    except _NotStrict as exc:
        raise PackError(f"{path}: {exc}") from None
    if isinstance(data, dict) and data.get("schema_version") != SCHEMA_VERSION and data.get("kind", "pair") == "pair":
        raise PackError(
            f"{path}: schema_version {data.get('schema_version')!r}, this stamp reads {SCHEMA_VERSION} "
            f"(export the pack again with this stamp)"
        )
    if not isinstance(data, dict):
        raise PackError(f"{path}: not a JSON object")
    return data


def pack_kind(pack_dir: str | Path) -> str:
    """``"pair"`` (a group pack: adapter + reverter) or ``"agent"`` (an agent's own fusion + decoder)."""
    kind = read_manifest_json(pack_dir).get("kind", "pair")
    if kind not in ("pair", "agent"):
        raise PackError(f"{Path(pack_dir) / MANIFEST}: kind {kind!r}, expected 'pair' or 'agent'")
    return kind


def load_manifest(pack_dir: str | Path, schema: type[BaseModel] | None = None):
    """Read and validate ``manifest.json`` against ``schema`` (default :class:`Manifest`, a group pack);
    every problem is a PackError naming the pack and field."""
    data = read_manifest_json(pack_dir)
    try:
        return (schema or Manifest).model_validate(data)
    except ValidationError as exc:
        raise PackError(f"{Path(pack_dir) / MANIFEST}: {validation_message(exc)}") from None
