"""The FeatureSpec contract (docs/design.md, section Contracts).

A FeatureSpec describes a BEV feature map: its channel count, its grid size and
the metric extent it covers in the agent frame (x forward, y left, metres).
Row index grows with x, column index grows with y, so cell ``[r, c]`` covers
``x_min + r * mpc_x ... x_min + (r + 1) * mpc_x`` and the same for y.

This module is torch-free: the runtime and the pack manifest import it.

It is also the one schema of a feature spec: pydantic models (pack manifests,
zoo cards, fit records) hold a ``FeatureSpec`` field directly. Pydantic validates
it with :meth:`FeatureSpec.from_dict`'s checks (so they refuse exactly what it
refuses, with the same messages), serialises it as :meth:`FeatureSpec.to_dict`
and describes it with :data:`JSON_SCHEMA`. Pydantic is imported only by pydantic.
"""

from __future__ import annotations

import copy
import json
import math
from dataclasses import asdict, dataclass
from typing import Any, Mapping

__all__ = ["FeatureSpec", "FeatureSpecError", "FIELDS", "JSON_SCHEMA", "validation_message"]

FIELDS = ("channels", "height", "width", "x_min", "y_min", "x_max", "y_max")

JSON_SCHEMA: dict[str, Any] = {
    "title": "FeatureSpec",
    "description": "A BEV feature map: channels, grid size (rows along x, columns along y) and the metric extent "
    "(agent frame, metres, x forward, y left) it covers.",
    "type": "object",
    "properties": {
        **{name: {"type": "integer", "exclusiveMinimum": 0} for name in FIELDS[:3]},
        **{name: {"type": "number"} for name in FIELDS[3:]},
    },
    "required": list(FIELDS),
    "additionalProperties": False,
}


class FeatureSpecError(ValueError):
    """A FeatureSpec is invalid or two specs cannot be related."""


def _finite(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise FeatureSpecError(f"FeatureSpec.{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise FeatureSpecError(f"FeatureSpec.{name} must be finite, got {value!r}")
    return v


@dataclass(frozen=True)
class FeatureSpec:
    channels: int
    height: int
    width: int
    x_min: float
    y_min: float
    x_max: float
    y_max: float

    def __post_init__(self) -> None:
        for name in ("channels", "height", "width"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise FeatureSpecError(f"FeatureSpec.{name} must be a positive integer, got {value!r}")
        for name in ("x_min", "y_min", "x_max", "y_max"):
            object.__setattr__(self, name, _finite(name, getattr(self, name)))
        if self.x_max <= self.x_min:
            raise FeatureSpecError(f"FeatureSpec extent: x_max ({self.x_max}) must exceed x_min ({self.x_min})")
        if self.y_max <= self.y_min:
            raise FeatureSpecError(f"FeatureSpec extent: y_max ({self.y_max}) must exceed y_min ({self.y_min})")

    # -- as a pydantic field ----------------------------------------------
    @classmethod
    def __get_pydantic_core_schema__(cls, source: Any, handler: Any) -> Any:
        from pydantic_core import core_schema

        def validate(value: Any) -> "FeatureSpec":
            return value if isinstance(value, cls) else cls._from_mapping(value)

        return core_schema.no_info_plain_validator_function(
            validate,
            ref=f"{cls.__module__}.{cls.__qualname__}",
            serialization=core_schema.plain_serializer_function_ser_schema(lambda spec: spec.to_dict()),
        )

    @classmethod
    def __get_pydantic_json_schema__(cls, core_schema: Any, handler: Any) -> dict[str, Any]:
        return copy.deepcopy(JSON_SCHEMA)

    # -- derived geometry -------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int]:
        """(C, H, W) of one feature map."""
        return (self.channels, self.height, self.width)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        return (self.x_min, self.y_min, self.x_max, self.y_max)

    @property
    def metres_per_cell(self) -> tuple[float, float]:
        """(metres per row along x, metres per column along y)."""
        return ((self.x_max - self.x_min) / self.height, (self.y_max - self.y_min) / self.width)

    @property
    def size_m(self) -> tuple[float, float]:
        return (self.x_max - self.x_min, self.y_max - self.y_min)

    def cell_centers(self) -> tuple[list[float], list[float]]:
        """Metric centres of the rows (x) and columns (y)."""
        mx, my = self.metres_per_cell
        xs = [self.x_min + (i + 0.5) * mx for i in range(self.height)]
        ys = [self.y_min + (j + 0.5) * my for j in range(self.width)]
        return xs, ys

    def with_channels(self, channels: int) -> "FeatureSpec":
        return FeatureSpec(channels, self.height, self.width, *self.extent)

    def overlap(self, other: "FeatureSpec") -> float:
        """Area (m^2) of the intersection of the two metric extents."""
        dx = min(self.x_max, other.x_max) - max(self.x_min, other.x_min)
        dy = min(self.y_max, other.y_max) - max(self.y_min, other.y_min)
        return max(dx, 0.0) * max(dy, 0.0)

    def check_resizable_to(self, other: "FeatureSpec") -> None:
        """Raise unless a bilinear resize from self to other is meaningful.

        A resize maps extent onto extent, so the two must cover the same metric
        region (within half a cell of the coarser grid); otherwise features
        would be stretched onto places they do not describe.
        """
        if self.overlap(other) <= 0.0:
            raise FeatureSpecError(
                f"extents do not overlap: {self.extent} vs {other.extent}; "
                "a feature map cannot be resized onto a region it does not cover"
            )
        tol = 0.5 * max(*self.metres_per_cell, *other.metres_per_cell)
        diffs = [abs(a - b) for a, b in zip(self.extent, other.extent)]
        if max(diffs) > tol:
            raise FeatureSpecError(
                f"extents differ by up to {max(diffs):.3f} m (> {tol:.3f} m, half a cell): "
                f"{self.extent} vs {other.extent}; resizing would misplace features"
            )

    # -- serialisation ----------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def _from_mapping(cls, data: Any) -> "FeatureSpec":
        """:meth:`from_dict` without the ``where`` prefix (pydantic names the field itself)."""
        if not isinstance(data, Mapping):
            raise FeatureSpecError(f"expected an object, got {type(data).__name__}")
        missing = [f for f in FIELDS if f not in data]
        extra = [k for k in data if k not in FIELDS]
        if missing:
            raise FeatureSpecError(f"missing field(s) {', '.join(missing)}")
        if extra:
            raise FeatureSpecError(f"unknown field(s) {', '.join(map(str, extra))}")
        return cls(**{f: data[f] for f in FIELDS})

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "FeatureSpec") -> "FeatureSpec":
        try:
            return cls._from_mapping(data)
        except FeatureSpecError as exc:
            raise FeatureSpecError(f"{where}: {exc}") from None

    @classmethod
    def from_json(cls, text: str, where: str = "FeatureSpec") -> "FeatureSpec":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise FeatureSpecError(f"{where}: not valid JSON ({exc})") from None
        return cls.from_dict(data, where)

    @classmethod
    def square(cls, channels: int, cells: int, half_extent_m: float) -> "FeatureSpec":
        """A square grid of ``cells`` x ``cells`` centred on the agent."""
        return cls(channels, cells, cells, -half_extent_m, -half_extent_m, half_extent_m, half_extent_m)


def validation_message(exc: Any) -> str:
    """The first problem of a pydantic ValidationError as ``field.path: message``; a ValueError raised by a
    validator (a FeatureSpecError, a model's own check) keeps its own words, without pydantic's prefix."""
    e = exc.errors()[0]
    err = (e.get("ctx") or {}).get("error")
    msg = str(err) if isinstance(err, Exception) else e["msg"]
    where = ".".join(str(x) for x in e["loc"])
    return f"{where}: {msg}" if where else msg
