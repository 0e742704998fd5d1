"""The heterogeneous evaluation in motion: every message as old as the radio makes it (``stamp eval hetero
--latency``).

A sequence of the simulated world (:mod:`stamp_deploy.world.sequence`) has every CAV capture at 10 Hz on its own
clock. The ego fuses at its last capture; with a latency of L, the message a neighbour's engine has delivered by
then is its newest capture made at least L earlier, so its age is L plus the offset between the two capture clocks
(up to one period): at L = 0 the messages are still up to 100 ms old, as on the road. Ground truth is where the
vehicles are at the ego's capture. Each message is warped from its sender's pose at capture to the ego's pose at the
ego's frame time, so both vehicles' motion is compensated by the warp; rows that bring messages forward
(``compensate``) also carry its moving objects, from the sender's previous capture. Poses are the clean ones (pose
noise is the other axis: ``stamp eval hetero --noise``).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Callable, Sequence

import numpy as np
import torch

from ..runtime.motion import BASELINE_S
from ..world.loader import collate_scenes
from ..world.sequence import PERIOD_S
from .hetero import SETTINGS, HeteroSetting, Moment, _accumulators, _result, _Scene, _score_scene, _start

__all__ = ["LATENCIES_MS", "captures", "evaluate_latency", "message_ages"]

LATENCIES_MS = (0, 100, 200, 300, 400)


def captures(seq, latency_s: float) -> tuple[list[int], list[int]]:
    """(the capture of each CAV the ego fuses at its last capture with messages ``latency_s`` late, the earlier
    capture of each that motion is estimated from): the ego's last capture, and each neighbour's newest made at
    least ``latency_s`` before it, with the one :data:`~stamp_deploy.runtime.motion.BASELINE_S` before that (the
    one before it where the sequence starts later). ValueError when the sequence is too short for a neighbour to
    have a capture and one before it."""
    times = seq.times
    last = seq.num_frames - 1
    at = times[last, 0]
    picks, before = [last], [last - 1]
    for k in range(1, seq.num_agents):
        sent = np.flatnonzero(times[:, k] + latency_s <= at + 1e-9)
        if len(sent) == 0 or sent[-1] < 1:
            raise ValueError(
                f"sequence {seq.scene_id}: {seq.num_frames} captures at {1 / (times[1, 0] - times[0, 0]):.0f} Hz "
                f"are too few for a latency of {latency_s * 1000:.0f} ms"
            )
        n = int(sent[-1])
        picks.append(n)
        before.append(max(0, n - round(BASELINE_S / PERIOD_S)))
    return picks, before


def message_ages(seq, latency_s: float) -> np.ndarray:
    """(A - 1,) seconds: how old each neighbour's message is at the ego's frame time."""
    picks, _ = captures(seq, latency_s)
    times = seq.times
    return np.array([times[picks[0], 0] - times[picks[k], k] for k in range(1, seq.num_agents)])


class _Encoded:
    """Every model's feature of every capture of a sequence that some latency needs, each encoded once."""

    def __init__(self, setting: HeteroSetting, names: list[str], seq, cuts: dict):
        needed: dict[int, set[int]] = {}
        for picks, before in cuts.values():
            for k, n in [*enumerate(picks), *enumerate(before)]:
                needed.setdefault(n, set()).add(k)
        self.rows: dict[tuple[int, int], dict] = {}
        for n, cavs in sorted(needed.items()):
            cavs = sorted(cavs)
            scene = seq.scene([n] * seq.num_agents)
            scene.agents = [scene.agents[k] for k in cavs]
            batch = collate_scenes([scene])
            feats = {m: setting.agents[m].encode(batch) for m in names}
            for i, k in enumerate(cavs):
                self.rows[(n, k)] = {m: feats[m][i : i + 1] for m in names}

    def of(self, names: list[str], picks: list[int]) -> dict:
        """{model: (A, C, H, W)}: CAV k's feature at capture ``picks[k]``, by every model."""
        return {m: torch.cat([self.rows[(n, k)][m] for k, n in enumerate(picks)]) for m in names}


def _scene_at(setting, names, seq, encoded: _Encoded, index: int, picks, before) -> _Scene:
    """The scene the ego fuses with the captures ``picks`` (``before``: each one's previous capture). Its ground
    truth is the same at every latency: the vehicles where they are at the ego's capture, those that some CAV's
    LiDAR hits at its last capture (the one nearest the ego's)."""
    scene = seq.scene(picks)
    last = seq.num_frames - 1
    scene.agents = [replace(a, lidar_hits=seq.frames[last][k].lidar_hits) for k, a in enumerate(scene.agents)]
    batch = collate_scenes([scene])
    times = seq.times
    moment = Moment(
        at=float(times[picks[0], 0]),
        times=np.array([times[n, k] for k, n in enumerate(picks)]),
        previous=encoded.of(names, before),
        previous_times=np.array([times[n, k] for k, n in enumerate(before)]),
        previous_poses=np.stack([seq.frames[n][k].lidar_pose for k, n in enumerate(before)]),
    )
    return _Scene(index, batch, encoded.of(names, picks), {0.0: batch.lidar_pose.numpy().copy()}, moment)


@torch.no_grad()
def evaluate_latency(
    setting: HeteroSetting,
    sequences: Sequence,
    latencies_ms: Sequence[int] = LATENCIES_MS,
    progress: Callable[[int], None] | None = None,
    settings: Sequence[str] = SETTINGS,
    variants: dict[str, HeteroSetting] | None = None,
    egos: Sequence[str] | None = None,
) -> dict:
    """``{"latency=L": {row: {ego: metrics}}, "age_ms": {L: mean age of the messages}}`` on ``sequences``: rows as
    :func:`~stamp_deploy.evaluate.hetero.evaluate_hetero`'s, every model encoding each capture it needs once."""
    if not latencies_ms or any(not (0 <= float(v) <= 10_000) for v in latencies_ms):
        raise ValueError(f"latencies must be milliseconds between 0 and 10000, got {list(latencies_ms)}")
    names, egos, rows, _ = _start(setting, settings, variants, egos, (0.0,))
    accs = {L: _accumulators(setting, rows, egos, (0.0,)) for L in latencies_ms}
    ages: dict = {L: [] for L in latencies_ms}
    for si in range(len(sequences)):
        seq = sequences[si]
        cuts = {L: captures(seq, L / 1000) for L in latencies_ms}
        encoded = _Encoded(setting, names, seq, cuts)
        for L, (picks, before) in cuts.items():
            scene = _scene_at(setting, names, seq, encoded, si, picks, before)
            _score_scene(scene, setting, names, egos, rows, (0.0,), accs[L])
            ages[L].extend(message_ages(seq, L / 1000).tolist())
        if progress:
            progress(1)
    out = {f"latency={L}": _result(rows, egos, (0.0,), accs[L])["sigma=0.0"] for L in latencies_ms}
    out["age_ms"] = {str(L): round(1000 * float(np.mean(a)), 1) if a else None for L, a in ages.items()}
    return out
