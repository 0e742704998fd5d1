"""Short 10 Hz sequences of the simulated world (numpy only).

A sequence starts from the snapshot scene of its seed (:func:`simulate_scene`'s
static world, vehicles, ids and CAVs at t = 0) and lets the traffic drive:

* A vehicle on the road drives straight along the road axis nearest its heading
  (the static world's ``rotation`` or ``rotation + pi/2``, in the direction its
  heading points), at a constant speed drawn uniform in [``SPEED_MIN``,
  ``SPEED_MAX``] m/s (3 to 14 m/s: slow urban traffic to 50 km/h). Parked
  vehicles (off the road) stay where they are. CAVs drive too.
* No two vehicles' footprint circles (radius ``0.5 * hypot(l, w)``, as
  :func:`~stamp_deploy.world.scene.place_vehicles` uses) come closer than
  ``r_i + r_j + MIN_CLEARANCE`` (or their distance at t = 0, if that is
  smaller) at any capture time of any CAV: while a pair would, one of them is
  held (speed 0): the one behind when both drive the same way, else the
  faster one, else the one moving. Everything held is the snapshot itself, so
  this ends.
* Each CAV captures (LiDAR sweep and four camera images) every ``PERIOD_S``
  seconds on its own clock: CAV k's n-th capture happens at
  ``n * PERIOD_S + phases[k]``, ``phases[0] == 0`` and the other phases drawn
  uniform in [0, ``PERIOD_S``).

Randomness: the layout uses the snapshot's generator ``default_rng(seed)``
exactly as :func:`simulate_scene` does; the motion and the phases come from
``default_rng([seed, 1])`` and capture n of CAV k's sensor noise from
``default_rng([seed, 2, n, k])``, so sequences change no snapshot and the same
seed always gives the same sequence.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .raycast import on_road
from .sample import AgentFrame, RoadMap, Scene
from .simulate import WorldConfig, capture, layout_scene

__all__ = [
    "PERIOD_S",
    "SEQUENCE_FRAMES",
    "SPEED_MIN",
    "SPEED_MAX",
    "MIN_CLEARANCE",
    "SceneSequence",
    "simulate_sequence",
]

PERIOD_S = 0.1  # 10 Hz
SEQUENCE_FRAMES = (
    7  # captures per CAV: 0.6 s, enough for a 400 ms delay plus a capture-clock offset plus one earlier frame
)
SPEED_MIN = 3.0  # m/s
SPEED_MAX = 14.0  # m/s
MIN_CLEARANCE = 0.3  # m between footprint circles (the smallest gap place_vehicles leaves)


@dataclass
class SceneSequence:
    """One short sequence: the world's motion and every CAV's captures.

    ``start`` is the snapshot scene's vehicles at t = 0 and ``velocity`` their
    constant world-frame velocity (m/s; 0 for parked or held vehicles).
    ``agents`` are the CAVs' indices into the vehicles in the snapshot's
    order (``agents[0]`` is the default ego); ``frames[n][k]`` is CAV k's
    n-th capture, made at ``times[n, k]``.
    """

    scene_id: int
    road_map: RoadMap
    vehicle_ids: np.ndarray  # (V,) int64
    start: np.ndarray  # (V, 7) world boxes at t = 0
    velocity: np.ndarray  # (V, 2) m/s
    agents: list[int]
    phases: np.ndarray  # (A,) seconds in [0, PERIOD_S), phases[0] == 0
    frames: list[list[AgentFrame]]

    def __post_init__(self) -> None:
        self.vehicle_ids = np.asarray(self.vehicle_ids, dtype=np.int64).reshape(-1)
        self.start = np.asarray(self.start, dtype=np.float64).reshape(-1, 7)
        self.velocity = np.asarray(self.velocity, dtype=np.float64).reshape(-1, 2)
        self.agents = [int(a) for a in self.agents]
        self.phases = np.asarray(self.phases, dtype=np.float64).reshape(-1)
        v = len(self.start)
        if len(self.vehicle_ids) != v or len(self.velocity) != v:
            raise ValueError(f"sequence {self.scene_id}: start, velocity and vehicle_ids disagree on the vehicle count")
        if len(self.phases) != len(self.agents) or any(len(row) != len(self.agents) for row in self.frames):
            raise ValueError(f"sequence {self.scene_id}: every frame needs one capture per CAV, and one phase per CAV")

    @property
    def num_frames(self) -> int:
        return len(self.frames)

    @property
    def num_agents(self) -> int:
        return len(self.agents)

    @property
    def times(self) -> np.ndarray:
        """(N, A) float64 seconds: capture n of CAV k at ``n * PERIOD_S + phases[k]``."""
        return np.arange(self.num_frames, dtype=np.float64)[:, None] * PERIOD_S + self.phases[None, :]

    def boxes_at(self, t: float) -> np.ndarray:
        """(V, 7) world boxes at time ``t``: ``start`` with x, y advanced by ``velocity * t``."""
        boxes = self.start.copy()
        boxes[:, :2] += self.velocity * float(t)
        return boxes

    def scene(self, picks: Sequence[int], at: float | None = None) -> Scene:
        """The Scene the rest of the pipeline consumes: CAV k's capture ``picks[k]`` (its AgentFrame as
        captured), and the vehicles at time ``at`` (default the first CAV's capture time
        ``times[picks[0], 0]``: the ground truth is where things are when the ego captures).
        ``timestamp`` is ``at`` in whole milliseconds."""
        picks = [int(p) for p in picks]
        if len(picks) != self.num_agents:
            raise ValueError(f"sequence {self.scene_id}: {len(picks)} picks for {self.num_agents} CAVs")
        if any(not 0 <= p < self.num_frames for p in picks):
            raise IndexError(f"sequence {self.scene_id}: picks {picks} outside its {self.num_frames} frames")
        if at is None:
            at = float(self.times[picks[0], 0])
        agents = [self.frames[p][k] for k, p in enumerate(picks)]
        return Scene(self.scene_id, int(round(at * 1000)), self.road_map, self.boxes_at(at), self.vehicle_ids, agents)


def _axis_directions(heading: np.ndarray, rotation: float) -> np.ndarray:
    """(V, 2) unit vectors: of the four road directions (``rotation + j * pi/2``), the one nearest each heading."""
    dirs = rotation + np.arange(4) * np.pi / 2
    unit = np.stack([np.cos(dirs), np.sin(dirs)], axis=1)  # (4, 2)
    h = np.stack([np.cos(heading), np.sin(heading)], axis=1)  # (V, 2)
    return unit[np.argmax(h @ unit.T, axis=1)]


def _first_conflict(
    start: np.ndarray, velocity: np.ndarray, times: np.ndarray, allowed: np.ndarray
) -> tuple[int, int] | None:
    """The pair (i, j) that comes closer than ``allowed[i, j]`` first among ``times``, or None."""
    for t in np.sort(times):
        xy = start[:, :2] + velocity * t
        d = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
        bad = np.argwhere(np.triu(d < allowed, k=1))
        if len(bad):
            return int(bad[0, 0]), int(bad[0, 1])
    return None


def _to_hold(i: int, j: int, start: np.ndarray, velocity: np.ndarray) -> int:
    """Which of a conflicting pair stops: the one behind if both drive the same way, else the faster one."""
    si, sj = np.hypot(*velocity[i]), np.hypot(*velocity[j])
    if si == 0 or sj == 0:
        return i if si > 0 else j
    ui, uj = velocity[i] / si, velocity[j] / sj
    if ui @ uj > 0.5:
        ahead = (start[j, :2] - start[i, :2]) @ ui  # j's lead over i along their direction
        return i if ahead > 0 else j
    return i if si >= sj else j


def plan_motion(
    start: np.ndarray, roads: np.ndarray, rotation: float, times: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """(V, 2) constant velocities of the vehicles ``start`` (world boxes at t = 0): see the module docstring.

    ``times`` are every capture time of every CAV; no pair of footprint circles
    violates its clearance at any of them.
    """
    v = len(start)
    speed = rng.uniform(SPEED_MIN, SPEED_MAX, size=v)  # drawn for every vehicle, so the draws do not depend on roads
    moving = on_road(start[:, :2], roads)
    velocity = np.where(moving[:, None], _axis_directions(start[:, 6], rotation) * speed[:, None], 0.0)
    radius = 0.5 * np.hypot(start[:, 3], start[:, 4])
    d0 = np.hypot(start[:, None, 0] - start[None, :, 0], start[:, None, 1] - start[None, :, 1])
    allowed = np.minimum(radius[:, None] + radius[None, :] + MIN_CLEARANCE, d0)
    while (pair := _first_conflict(start, velocity, times, allowed)) is not None:
        velocity[_to_hold(*pair, start, velocity)] = 0.0
    return velocity


def simulate_sequence(seed: int, cfg: WorldConfig | None = None, frames: int = SEQUENCE_FRAMES) -> SceneSequence:
    """The sequence of ``seed``: the snapshot scene of ``seed`` at t = 0, then ``frames`` captures per CAV."""
    if frames < 1:
        raise ValueError(f"a sequence needs at least one frame, got {frames}")
    cfg = cfg or WorldConfig()
    try:
        layout = layout_scene(np.random.default_rng(seed), cfg)
    except RuntimeError as exc:
        raise RuntimeError(f"seed {seed}: {exc}") from None
    motion_rng = np.random.default_rng([seed, 1])
    a = len(layout.agents)
    phases = np.concatenate([[0.0], motion_rng.uniform(0.0, PERIOD_S, size=a - 1)])
    times = np.arange(frames)[:, None] * PERIOD_S + phases[None, :]
    velocity = plan_motion(layout.vehicles, layout.static.roads, layout.static.rotation, times.ravel(), motion_rng)
    seq = SceneSequence(
        int(seed), layout.road_map, layout.vehicle_ids, layout.vehicles, velocity, layout.agents, phases, []
    )
    for n in range(frames):
        row = []
        for k, agent in enumerate(layout.agents):
            vehicles = seq.boxes_at(times[n, k])
            row.append(capture(cfg, layout, vehicles, agent, np.random.default_rng([seed, 2, n, k])))
        seq.frames.append(row)
    return seq
