"""The JSON Schemas of stamp's files, generated from the pydantic models that validate them.

=========================== ============================================== ==========================
file                        what                                           model
=========================== ============================================== ==========================
``manifest.schema.json``    a group pack's ``manifest.json``               :class:`~stamp_deploy.pack.manifest.Manifest`
``agent-manifest.schema.json`` an agent pack's ``manifest.json``           :class:`~stamp_deploy.pack.agent_manifest.AgentManifest`
``card.schema.json``        a zoo card, ``zoo/NAME.json``                  :class:`~stamp_deploy.zoo.registry.ModelCard`
``fit.schema.json``         a fit's ``fit.json``                           :class:`~stamp_deploy.cfa.record.FitRecord`
=========================== ============================================== ==========================

They are published in ``docs/schemas/`` for tools outside Python; ``tests/test_schemas.py``
fails when a published schema differs from what the models give now. Regenerate them with
``stamp schemas --out docs/schemas`` (:func:`write_schemas`).

This module sits beside :mod:`stamp_deploy.export` in the layers: it reads the vehicle side
(``pack``) and ``zoo``/``cfa`` alike.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from .atomic import write_text
from .cfa.record import FitRecord
from .pack.agent_manifest import AgentManifest
from .pack.manifest import Manifest
from .zoo.registry import ModelCard

__all__ = ["DIALECT", "SCHEMAS", "REGENERATE", "schemas", "schema_text", "write_schemas"]

DIALECT = "https://json-schema.org/draft/2020-12/schema"  # what pydantic generates
REGENERATE = "stamp schemas --out docs/schemas"

SCHEMAS: dict[str, type[BaseModel]] = {
    "manifest.schema.json": Manifest,
    "agent-manifest.schema.json": AgentManifest,
    "card.schema.json": ModelCard,
    "fit.schema.json": FitRecord,
}


def schemas() -> dict[str, dict[str, Any]]:
    """``{file name: JSON Schema}`` of every published schema, as the models give them now."""
    return {name: {"$schema": DIALECT, **model.model_json_schema()} for name, model in SCHEMAS.items()}


def schema_text(schema: dict[str, Any]) -> str:
    """A schema as its published file holds it (stable: the same models give the same bytes)."""
    return json.dumps(schema, indent=2, ensure_ascii=False) + "\n"


def write_schemas(folder: str | Path) -> list[Path]:
    """Write every schema into ``folder`` (created if missing); returns the files written."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return [write_text(folder / name, schema_text(schema)) for name, schema in schemas().items()]
