"""``fit.json``: the record of a finished ``stamp fit-adapter`` (schema ``docs/schemas/fit.schema.json``).

Written by :func:`~stamp_deploy.cfa.fit.fit_pair` beside ``pair.safetensors``
and read by :func:`~stamp_deploy.cfa.job.load_pair` (so by ``stamp export``,
``stamp group`` and the evaluations): who was fitted against what (model
digests, FeatureSpecs, protocol id/version), on which data, with which recipe,
what it cost and what it measured on held-out scenes.

Validated on write and on read. Keys this schema does not name are kept as
they are (a fit.json has never refused them); the JSON written is exactly the
record's content, in the order it was given.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ..atomic import write_json
from ..spec import FeatureSpec, validation_message

__all__ = ["FIT_JSON", "FIT_SCHEMA_VERSION", "FitRecord", "read_fit"]

FIT_JSON = "fit.json"
FIT_SCHEMA_VERSION = 1
_SHA256 = r"^[0-9a-f]{64}$"


class _Part(BaseModel):
    model_config = ConfigDict(extra="allow")


class FitAgent(_Part):
    ref: str  # zoo name or package.module:factory
    sha256: str = Field(pattern=_SHA256)  # digest of the agent's weights the pair was fitted for
    feature_spec: FeatureSpec
    task: Optional[str] = None
    main_metric: str


class FitProtocol(_Part):
    name: str  # the protocol's zoo name
    id: str
    version: str
    weights_sha256: Optional[str] = None
    feature_spec: FeatureSpec


class FitPair(_Part):
    """``AdapterReverterPair.config()``."""

    local: FeatureSpec
    protocol: FeatureSpec
    kind: str
    hidden: int
    blocks: int


class FitWallTimes(_Part):
    fit: float
    validation: float
    feature_cache_build: dict[str, float] = {}
    encoders_without_cache: Optional[float] = None


class FitValidation(_Part):
    """Measures on held-out scenes (what group admission rules read)."""

    scenes: int
    feature_mse_adapt: float
    feature_mse_revert: float
    protocol_metric_on_adapted: dict[str, float]  # {the protocol's main metric: value}
    local_metric_on_reverted: dict[str, float]  # {the agent's main metric: value}


class FitRecord(_Part):
    schema_version: Literal[1]
    agent: FitAgent
    protocol: FitProtocol
    data: dict[str, Any]  # the paired data's identity (simulated world digest and sizes, or an OPV2V folder)
    pair: FitPair
    num_parameters: dict[str, int]  # adapter, reverter, total
    recipe: dict[str, Any]  # FitRecipe.to_dict(); a key older fits lack takes its default
    epochs: list[dict[str, Any]]  # per epoch: lr and the loss terms
    wall_s: FitWallTimes
    feature_cache: Optional[dict[str, dict[str, Any]]] = None  # per cache: dir, reused, model_sha256
    data_parallel: Optional[dict[str, Any]] = None  # processes, backend
    validation: FitValidation

    def to_dict(self) -> dict[str, Any]:
        """The record as fit.json holds it (what was given, nothing added)."""
        return self.model_dump(exclude_unset=True)

    def write(self, path: str | Path) -> Path:
        return write_json(path, self.to_dict())


def read_fit(path: str | Path) -> FitRecord:
    """The validated record of a ``fit.json``; a ValueError naming the file and the field otherwise."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not a fit.json written by `stamp fit-adapter` (not JSON: {exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: not a fit.json written by `stamp fit-adapter` (not a JSON object)")
    try:
        return FitRecord.model_validate(data)
    except ValidationError as exc:
        raise ValueError(f"{path}: not a fit.json written by `stamp fit-adapter` ({validation_message(exc)})") from None
