"""The JSON Schemas published in docs/schemas/ are the ones the code's models give, and describe real files."""

import json
from pathlib import Path

from stamp_deploy.schemas import REGENERATE, SCHEMAS, schema_text, schemas, write_schemas
from stamp_deploy.spec import FIELDS
from stamp_deploy.zoo.registry import list_cards

PUBLISHED = Path(__file__).resolve().parents[1] / "docs" / "schemas"


def test_published_schemas_are_up_to_date():
    current = schemas()
    stale = [
        name
        for name, schema in current.items()
        if not (PUBLISHED / name).is_file() or (PUBLISHED / name).read_text() != schema_text(schema)
    ]
    unknown = sorted(p.name for p in PUBLISHED.glob("*.schema.json") if p.name not in current)
    assert not stale and not unknown, (
        f"docs/schemas is out of date with the code (differs or missing: {stale}; no model for: {unknown}); "
        f"regenerate them with `{REGENERATE}` and remove the files no model gives"
    )


def test_write_schemas_writes_every_schema_as_published(tmp_path):
    written = write_schemas(tmp_path / "out")
    assert sorted(p.name for p in written) == sorted(SCHEMAS)
    for p in written:
        schema = json.loads(p.read_text())
        assert schema["$schema"].startswith("https://json-schema.org/") and schema["type"] == "object"
        assert p.read_text() == schema_text(schemas()[p.name])


def test_card_schema_describes_the_shipped_cards():
    schema = schemas()["card.schema.json"]
    spec = schema["$defs"]["FeatureSpec"]
    assert spec["required"] == list(FIELDS) and spec["additionalProperties"] is False
    for card in list_cards():
        data = json.loads(card.path.read_text())
        missing = [k for k in schema["required"] if k not in data]
        assert not missing, f"{card.path}: lacks {missing} the schema requires"
        assert sorted(data["feature_spec"]) == sorted(spec["properties"])
        assert data["kind"] in schema["properties"]["kind"]["enum"]
        if data["kind"] == "protocol":
            assert set(schema["then"]["properties"]["protocol"]["required"]) <= set(data["protocol"])


def test_manifest_schemas_name_the_pack_contract():
    from stamp_deploy.pack.io import MANIFEST_DTYPES, PRECISIONS

    for name in ("manifest.schema.json", "agent-manifest.schema.json"):
        defs = schemas()[name]["$defs"]
        assert defs["TensorInfo"]["properties"]["dtype"]["enum"] == list(MANIFEST_DTYPES)
        assert defs["AgentIdentity"]["properties"]["feature_spec"] == {"$ref": "#/$defs/FeatureSpec"}
    entry = schemas()["manifest.schema.json"]["$defs"]["ModelEntry"]["properties"]
    assert entry["precision"]["enum"] == list(PRECISIONS)
    assert entry["input_spec"] == entry["output_spec"] == {"$ref": "#/$defs/FeatureSpec"}
