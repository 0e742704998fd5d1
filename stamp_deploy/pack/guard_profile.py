"""The guard's profile: what a pack records of its group's clean traffic, for one ego (no torch).

The record is part of the pack manifest's schema (:class:`~stamp_deploy.pack.manifest.Manifest` ``guard``), so a
manifest whose profile is malformed or of other tests is refused when the pack loads, by the same validation as
every other field. What each number is a threshold of, and why, is :mod:`stamp_deploy.runtime.guard`'s docstring;
how each is measured at export is :mod:`stamp_deploy.export.guard_profile`'s.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, ValidationError, field_validator, model_validator

__all__ = ["PROFILE_VERSION", "Floors", "Plausibility", "GuardProfile"]

PROFILE_VERSION = 6  # what the thresholds are thresholds of: a new test, or a test changed, is a new version


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _finite(values, where: str) -> None:
    flat = [v for row in values for v in (row if isinstance(row, list) else [row])]
    if not all(math.isfinite(v) for v in flat):
        raise ValueError(f"{where}: every number must be finite")


class Floors(_Strict):
    """The consensus floors for one sender model's messages (each the lowest score the guard accepts)."""

    agreement: float  # the detail correlation with the ego's own view, over the overlap
    witness: float  # the best detail correlation with another model's message, over their common overlap
    registration: float  # agreement at the claimed alignment less the best at an offset
    texture: float  # log of the message's detail over the ego's grid against its detail over its own grid

    @model_validator(mode="after")
    def _numbers(self) -> "Floors":
        _finite([self.agreement, self.witness, self.registration, self.texture], "floors")
        return self


class Plausibility(_Strict):
    """The protocol's feature distribution, as the plausibility test reads it: the per-channel statistics of a
    message (each channel's mean, then each channel's log spatial standard deviation: 2C numbers) standardised
    by ``center`` and ``scale`` and whitened by the principal ``components`` (rows, unit length) of their variance
    ``variances``, the rest of the variance ``residual`` per dimension."""

    center: list[float]  # (2C,)
    scale: list[float]  # (2C,) > 0
    components: list[list[float]]  # (R, 2C)
    variances: list[float]  # (R,) > 0
    residual: float  # > 0
    max_atypicality: float  # refuse above: the mean squared whitened statistic

    @model_validator(mode="after")
    def _shapes(self) -> "Plausibility":
        d = len(self.center)
        if not d or d % 2 or len(self.scale) != d:
            raise ValueError(f"plausibility: center and scale must both hold 2C numbers, got {d} and {len(self.scale)}")
        if len(self.components) != len(self.variances) or any(len(r) != d for r in self.components):
            raise ValueError(f"plausibility: components must be {len(self.variances)} rows of {d} numbers")
        _finite(
            [self.center, self.scale, *self.components, self.variances, self.residual, self.max_atypicality],
            "plausibility",
        )
        if min(self.scale) <= 0 or (self.variances and min(self.variances) <= 0) or self.residual <= 0:
            raise ValueError("plausibility: scales, variances and the residual must be positive")
        return self


class GuardProfile(_Strict):
    """What the guard knows of clean messages of a group, for one ego (recorded in that ego's pack)."""

    version: Literal[6]
    plausibility: Plausibility
    min_smoothness: float  # refuse below: mean neighbour-cell correlation of the channels
    basis: list[list[float]]  # (K, C): the protocol channels the consensus tests project each map onto
    min_overlap: float = 0.1  # fraction of the ego's grid a map must cover for a consensus test to judge it
    floors: Floors  # a sender whose model the profile does not know
    model_floors: dict[str, Floors] = {}  # sender model (its credential's) -> its floors
    calibration: dict = {}  # how it was measured: split, scenes, messages, score quantiles, time

    @field_validator("version", mode="before")
    @classmethod
    def _version(cls, v):
        if v != PROFILE_VERSION:
            raise ValueError(
                f"version {v}, this engine's guard reads version {PROFILE_VERSION} (its tests changed): "
                "export the pack again"
            )
        return v

    @model_validator(mode="after")
    def _consistent(self) -> "GuardProfile":
        c = len(self.plausibility.center) // 2
        if not self.basis or any(len(r) != c for r in self.basis):
            raise ValueError(f"basis must be rows of {c} numbers (the protocol's channels)")
        _finite([*self.basis, self.min_smoothness, self.min_overlap], "guard profile")
        if not all(isinstance(k, str) and k for k in self.model_floors):
            raise ValueError("model_floors must map model refs to floors")
        if not 0.0 < self.min_overlap <= 1.0:
            raise ValueError(f"min_overlap must be in (0, 1], got {self.min_overlap}")
        return self

    @property
    def channels(self) -> int:
        """C, the protocol feature's channels."""
        return len(self.basis[0])

    def floors_of(self, model: str | None) -> Floors:
        """The floors a message of ``model`` (its credential's; None: unknown) is judged at."""
        return self.model_floors.get(model, self.floors) if model else self.floors

    def to_dict(self) -> dict:
        return self.model_dump(mode="json")

    @classmethod
    def from_dict(cls, data, where: str = "guard profile") -> "GuardProfile":
        """The profile in ``data``; a ValueError naming ``where`` and the field when it is malformed."""
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            first = exc.errors()[0]
            loc = ".".join(str(p) for p in first["loc"]) or "profile"
            raise ValueError(f"{where}: {loc}: {first['msg'].removeprefix('Value error, ')}") from None
