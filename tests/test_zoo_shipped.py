"""The zoo that ships with the package: complete, consistent, loadable."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from stamp_deploy.zoo.definitions import DEFINITIONS
from stamp_deploy.zoo.registry import list_cards, load_model, sha256_file, zoo_dir
from stamp_deploy.zoo.trainer import architecture_of

CARDS = list_cards()


def test_every_definition_is_published():
    assert {c.name for c in CARDS} == set(DEFINITIONS)
    kinds = {c.name: c.kind for c in CARDS}
    assert kinds["protocol"] == "protocol" and sum(k == "agent" for k in kinds.values()) == 5


@pytest.mark.parametrize("card", CARDS, ids=lambda c: c.name)
def test_card_matches_its_weights_and_definition(card):
    assert sha256_file(card.weights_path) == card.sha256
    assert card.weights == f"{card.name}-{card.sha256[:8]}.safetensors"
    assert card.file_size == card.weights_path.stat().st_size
    assert card.architecture == architecture_of(card.name)
    model = load_model(card)
    assert sum(p.numel() for p in model.parameters()) == card.num_params
    m = card.metrics
    assert set(m["collab"]) == {"sigma=0.0", "sigma=0.2", "sigma=0.4"} and "sigma=0.0" in m["noncollab"]
    assert card.reproduce == f"stamp zoo train {card.name}"
    assert card.training["wall_s"] > 0 and card.recipe["data"]["train_samples"] > 0


def test_zoo_weights_are_small():
    total = sum(c.file_size for c in CARDS)
    assert total < 50e6
    # no stray weights: every safetensors file belongs to a card
    files = {p.name for p in zoo_dir().glob("*.safetensors")}
    assert files == {c.weights for c in CARDS}


def test_zoo_list_json_cli():
    stamp = shutil.which("stamp") or str(Path(sys.executable).with_name("stamp"))
    r = subprocess.run(
        [stamp, "zoo", "list", "--json"], capture_output=True, text=True, env={**os.environ, "COLUMNS": "200"}
    )
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout)
    for row in rows:
        assert {"name", "kind", "modality", "task", "feature_spec"} <= set(row)
    assert rows[0]["kind"] == "protocol"
