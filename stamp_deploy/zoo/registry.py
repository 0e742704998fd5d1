"""The zoo on disk: model cards (JSON) beside safetensors weights.

A card is written only by ``stamp zoo train`` (see :mod:`stamp_deploy.zoo.trainer`);
it records the architecture, FeatureSpec, task, parameter count, the weights'
file name (which carries the first 8 hex digits of its sha256, as torchvision
does) and full digest, the training recipe and data, the wall time, and the
metrics measured on the test split. Loading a model checks the digest first.

:class:`ModelCard` is the card's schema (pydantic, like the pack manifests; its
JSON Schema is ``docs/schemas/card.schema.json``). Unknown top-level keys are
ignored, as they always were; the FeatureSpec refuses unknown keys.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Literal, Optional

from pydantic import BaseModel, ConfigDict, PrivateAttr, ValidationError, model_validator

from ..atomic import sha256_file
from ..spec import FeatureSpec, validation_message

__all__ = [
    "ZooError",
    "ModelCard",
    "zoo_dir",
    "list_cards",
    "setting_agents",
    "load_card",
    "load_model",
    "sha256_file",
    "CARD_SCHEMA_VERSION",
]

CARD_SCHEMA_VERSION = 1
KINDS = ("protocol", "agent")
CARD_FIELDS = (
    "schema_version",
    "name",
    "kind",
    "modality",
    "task",
    "description",
    "architecture",
    "feature_spec",
    "weights",
    "sha256",
    "file_size",
    "num_params",
    "recipe",
    "training",
    "metrics",
    "reproduce",
)


class ZooError(ValueError):
    """A card is missing, malformed, or does not match its weights."""


def zoo_dir() -> Path:
    """``$STAMP_ZOO``, else the zoo shipped with the package (the ``stamp_zoo`` data package)."""
    env = os.environ.get("STAMP_ZOO")
    if env:
        return Path(env)
    import stamp_zoo

    return Path(stamp_zoo.__file__).parent


class ModelCard(BaseModel):
    """A zoo card (``zoo/NAME.json``)."""

    model_config = ConfigDict(
        extra="ignore",
        json_schema_extra={  # what _present checks beyond the field types
            "if": {"properties": {"kind": {"const": "protocol"}}},
            "then": {
                "required": ["protocol"],
                "properties": {"protocol": {"type": "object", "required": ["id", "version"]}},
            },
        },
    )

    schema_version: Literal[1]
    name: str
    kind: Literal["protocol", "agent"]
    modality: str
    task: str
    description: str
    architecture: dict[str, Any]  # the zoo definition (kept as written: its feature_spec is a dict)
    feature_spec: FeatureSpec
    weights: str
    sha256: str
    file_size: int
    num_params: int
    recipe: dict[str, Any]
    training: dict[str, Any]
    metrics: dict[str, Any]
    reproduce: str
    protocol: Optional[dict[str, Any]] = None  # protocol cards: id, version and weights_sha256
    _path: Optional[Path] = PrivateAttr(default=None)

    def __eq__(self, other: object) -> bool:  # the file a card was read from is not part of the card
        return type(other) is type(self) and self.model_dump() == other.model_dump()

    @model_validator(mode="before")
    @classmethod
    def _present(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            raise ValueError("a card must be a JSON object")
        missing = [k for k in CARD_FIELDS if k not in data]
        if missing:
            raise ValueError(f"card lacks {', '.join(missing)}")
        if data["schema_version"] != CARD_SCHEMA_VERSION:
            raise ValueError(f"card schema {data['schema_version']} is not the supported {CARD_SCHEMA_VERSION}")
        if data["kind"] not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {data['kind']!r}")
        if data["kind"] == "protocol":
            proto = data.get("protocol")
            if not isinstance(proto, dict) or not {"id", "version"} <= set(proto):
                raise ValueError("a protocol card needs protocol.id and protocol.version")
        return data

    @property
    def path(self) -> Path | None:
        """Where the card was read from or written to (not part of the card)."""
        return self._path

    @path.setter
    def path(self, value: Path | None) -> None:
        self._path = value

    def to_dict(self) -> dict:
        d = self.model_dump(exclude={"protocol"})
        d = {k: d[k] for k in CARD_FIELDS}
        if self.protocol is not None:
            d["protocol"] = self.protocol
        return d

    def summary(self) -> dict:
        """The stable fields scripts rely on (``stamp zoo list --json``)."""
        out = {
            "name": self.name,
            "kind": self.kind,
            "modality": self.modality,
            "task": self.task,
            "feature_spec": self.feature_spec.to_dict(),
            "num_params": self.num_params,
            "weights": self.weights,
            "sha256": self.sha256,
            "main_metric": self.metrics.get("main_metric"),
        }
        if self.protocol is not None:
            out["protocol"] = self.protocol
        return out

    @property
    def weights_path(self) -> Path:
        if self.path is None:
            raise ZooError(f"card {self.name} has no location on disk")
        return self.path.parent / self.weights

    @classmethod
    def from_dict(cls, data: dict, where: str) -> "ModelCard":
        """Validate a card's JSON object; a ZooError naming ``where`` and the field otherwise."""
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise ZooError(f"{where}: {validation_message(exc)}") from None


def list_cards(directory: str | Path | None = None) -> list[ModelCard]:
    """Every card in the zoo, protocols first, then by name."""
    d = Path(directory) if directory else zoo_dir()
    cards = []
    for path in sorted(d.glob("*.json")):
        cards.append(_read(path))
    return sorted(cards, key=lambda c: (c.kind != "protocol", c.name))


def setting_agents(directory: str | Path | None = None) -> list[str]:
    """The agents of the default heterogeneous setting: every agent card of the zoo except the shipped
    entries that exist only for the detection comparison (:data:`~stamp_deploy.zoo.definitions.COMPARISON_ONLY`)."""
    from .definitions import COMPARISON_ONLY

    return [c.name for c in list_cards(directory) if c.kind == "agent" and c.name not in COMPARISON_ONLY]


def _read(path: Path) -> ModelCard:
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ZooError(f"{path}: malformed card JSON ({exc})") from None
    card = ModelCard.from_dict(data, str(path))
    card.path = path
    return card


def load_card(name: str, directory: str | Path | None = None) -> ModelCard:
    d = Path(directory) if directory else zoo_dir()
    path = d / f"{name}.json"
    if not path.exists():
        known = ", ".join(c.name for c in list_cards(d)) or "none"
        raise ZooError(f"no zoo entry named {name!r} in {d} (known: {known})")
    return _read(path)


def load_model(name_or_card, directory: str | Path | None = None):
    """The AgentModel of a zoo entry with its weights, after checking their sha256."""
    from ..models.train import load_weights
    from .build import build_model

    card = name_or_card if isinstance(name_or_card, ModelCard) else load_card(name_or_card, directory)
    wpath = card.weights_path
    if not wpath.exists():
        raise ZooError(f"{card.path}: weights file {wpath.name} is missing")
    digest = sha256_file(wpath)
    if digest != card.sha256:
        raise ZooError(f"{wpath}: sha256 {digest[:12]}... does not match the card's {card.sha256[:12]}...")
    model = build_model(card.name, card.architecture)
    load_weights(model, wpath)
    model.eval()
    return model
