import json

import pytest

from stamp_deploy.spec import FeatureSpec, FeatureSpecError


def test_derived_geometry_and_json_round_trip():
    spec = FeatureSpec(64, 128, 64, -32.0, -16.0, 32.0, 16.0)
    assert spec.shape == (64, 128, 64)
    assert spec.metres_per_cell == (0.5, 0.5)
    xs, ys = spec.cell_centers()
    assert xs[0] == -31.75 and ys[-1] == 15.75
    again = FeatureSpec.from_json(spec.to_json())
    assert again == spec and hash(again) == hash(spec)
    assert json.loads(spec.to_json())["channels"] == 64


@pytest.mark.parametrize(
    "kwargs, needle",
    [
        (dict(channels=0), "channels must be a positive integer"),
        (dict(height=-3), "height must be a positive integer"),
        (dict(width=2.5), "width must be a positive integer"),
        (dict(x_max=-40.0), "x_max"),
        (dict(y_min=float("nan")), "y_min must be finite"),
    ],
)
def test_invalid_specs_are_refused(kwargs, needle):
    base = dict(channels=8, height=4, width=4, x_min=-1.0, y_min=-1.0, x_max=1.0, y_max=1.0)
    base.update(kwargs)
    with pytest.raises(FeatureSpecError, match=needle):
        FeatureSpec(**base)


def test_from_dict_names_missing_and_unknown_fields():
    with pytest.raises(FeatureSpecError, match="missing field.*width"):
        FeatureSpec.from_dict(
            {"channels": 1, "height": 2, "x_min": 0, "y_min": 0, "x_max": 1, "y_max": 1}, where="card.json"
        )
    with pytest.raises(FeatureSpecError, match="card.json: unknown field"):
        FeatureSpec.from_dict({**FeatureSpec.square(1, 2, 1.0).to_dict(), "depth": 3}, where="card.json")
    with pytest.raises(FeatureSpecError, match="not valid JSON"):
        FeatureSpec.from_json("{", where="x")


def test_resizability_between_specs():
    local = FeatureSpec.square(256, 64, 32.0)
    protocol = FeatureSpec.square(64, 128, 32.0)
    local.check_resizable_to(protocol)  # same extent, other grid and channels: fine
    shifted = FeatureSpec(64, 128, 128, 100.0, 100.0, 164.0, 164.0)
    with pytest.raises(FeatureSpecError, match="do not overlap"):
        local.check_resizable_to(shifted)
    bigger = FeatureSpec.square(64, 128, 51.2)
    with pytest.raises(FeatureSpecError, match="misplace"):
        local.check_resizable_to(bigger)
