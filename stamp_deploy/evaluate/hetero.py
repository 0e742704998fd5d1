"""The paper's heterogeneous evaluation (its Table 3 setting).

Every CAV of a scene runs one of the agent models: the ego runs the model
being evaluated, the others run the remaining models in a rotation that
depends on the scene. The ego is scored on its own task with its own metric
in three settings:

* ``non-collab``: the ego alone;
* ``collab w/o CFA``: neighbours' raw features resized onto the ego's
  FeatureSpec over channels and space (the reference code's identity adapter);
* ``STAMP``: neighbour k's adapter maps its feature to the protocol space,
  the ego's reverter maps it to the ego's local space.

Collaboration groups restrict who talks to whom: a neighbour's feature reaches
the ego only when both belong to a common group, through that group's pairs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch

from ..geometry.pose import PoseNoise
from ..geometry.warp import resize_features
from ..models.agent import FeatureBatch
from ..models.runner import noisy_poses, plain_metrics
from ..runtime.codecs import DTYPE_CODECS
from ..world.loader import collate_scenes

__all__ = [
    "Group",
    "HeteroSetting",
    "assign_types",
    "assemble",
    "assemble_runtime",
    "evaluate_hetero",
    "fuse_decode_runtime",
    "SETTINGS",
]

SETTINGS = ("non-collab", "collab w/o CFA", "STAMP")


@dataclass(frozen=True)
class Group:
    """A collaboration group: a protocol and its members, each with its own pair."""

    name: str
    protocol: str
    members: tuple[str, ...]


@dataclass
class HeteroSetting:
    """The agents of the evaluation and, per group, their adapter/reverter pairs.

    ``pairs[group][agent]`` is an AdapterReverterPair fitted against that
    group's protocol. Without explicit groups, one group holds every agent.
    """

    agents: dict  # name -> agent model
    pairs: dict  # group name -> {agent name -> pair}
    groups: list[Group] = field(default_factory=list)
    # Optional: agent name -> runtime Engine holding that agent's packs. With
    # engines, STAMP messages go through onnxruntime and the wire format:
    # the sender's engine adapts, the ego's engine reverts and warps.
    engines: dict | None = None
    wire_dtype: str = "float32"  # the raw codec of this dtype, unless ``codec`` is set
    # With engines: the message codec (runtime.compress.CHOICES) and byte budget per
    # message; every message's Encoding is appended to ``wire_log`` when it is a list.
    codec: str | None = None
    budget_bytes: int | None = None
    wire_log: list | None = None

    def __post_init__(self) -> None:
        if not self.groups:
            self.groups = [Group(name, "", tuple(members)) for name, members in self.pairs.items()]
        for g in self.groups:
            for m in g.members:
                if m not in self.agents:
                    raise ValueError(f"group {g.name}: member {m!r} is not an agent of the evaluation")
                if m not in self.pairs.get(g.name, {}):
                    raise ValueError(f"group {g.name}: no adapter/reverter pair for member {m!r}")

    def shared_group(self, a: str, b: str) -> Group | None:
        for g in self.groups:
            if a in g.members and b in g.members:
                return g
        return None


def assign_types(names: Sequence[str], ego: str, num_agents: int, scene_index: int) -> list[str]:
    """Model of each CAV of a scene: the ego's first, the others rotating with the scene."""
    others = [n for n in names if n != ego]
    return [ego] + [others[(k - 1 + scene_index) % len(others)] for k in range(1, num_agents)]


def assemble(
    setting: HeteroSetting, feats: dict, ego: str, types: list[str], mode: str, memo: dict | None = None
) -> tuple[torch.Tensor, list[int]]:
    """The features the ego fuses in ``mode`` (one of SETTINGS) and which CAVs they come from.

    ``feats[name]`` holds every CAV's feature as computed by model ``name``;
    CAV k runs model ``types[k]``. ``memo`` (one dict per scene and setting)
    keeps each sender's adapted feature for the other egos of the scene.
    """
    memo = {} if memo is None else memo
    own = feats[ego][0:1]
    if mode == "non-collab":
        return own, [0]
    if mode not in SETTINGS:
        raise ValueError(f"unknown setting {mode!r}; expected one of {SETTINGS}")
    target = setting.agents[ego].feature_spec
    rows, keep = [own], [0]
    for k in range(1, len(types)):
        t = types[k]
        f = feats[t][k : k + 1]
        if mode == "collab w/o CFA":
            rows.append(resize_features(f, setting.agents[t].feature_spec, target))
        else:
            g = setting.shared_group(ego, t)
            if g is None:
                continue  # no common group: this neighbour's message is not for the ego
            key = (g.name, t, k)
            if key not in memo:
                memo[key] = setting.pairs[g.name][t].adapter(f)
            rows.append(setting.pairs[g.name][ego].reverter(memo[key]))
        keep.append(k)
    return torch.cat(rows), keep


def assemble_runtime(
    setting: HeteroSetting, feats: dict, ego: str, types: list[str], poses: np.ndarray, memo: dict | None = None
):
    """STAMP through the engines: (features already in the ego frame, CAVs, poses for ``fuse``).

    Each neighbour's engine turns its feature into a wire message carrying its
    (noisy) pose, in the setting's codec and byte budget; the ego's engine reverts it and warps it into the ego's
    frame. ``fuse`` then gets the ego's pose for those rows, so its own warp is
    the identity. ``memo`` (one dict per scene and setting) keeps each sent
    message for the other egos of the scene.
    """
    memo = {} if memo is None else memo
    codec = setting.codec or DTYPE_CODECS[setting.wire_dtype]
    wires, keep = [], [0]
    for k in range(1, len(types)):
        g = setting.shared_group(ego, types[k])
        if g is None:
            continue
        key = (g.name, types[k], k, tuple(poses[k]))
        if key not in memo:
            sent = setting.engines[types[k]].broadcast(
                g.name,
                feats[types[k]][k : k + 1].detach().numpy(),
                sender=f"cav-{k}",
                pose=poses[k],
                timestamp=0.0,
                codec=codec,
                budget_bytes=setting.budget_bytes,
            )
            if setting.wire_log is not None:
                setting.wire_log.append(sent.encoding)
            memo[key] = sent.wire
        wires.append(memo[key])
        keep.append(k)
    rows = [feats[ego][0:1]]
    if wires:  # the ego's one receive call for the frame, as a vehicle makes it
        frame = setting.engines[ego].receive(wires, poses[0])
        if frame.refused:
            raise RuntimeError(f"the engine of {ego} refused a message of the evaluation: {frame.refused[0].text}")
        rows.append(torch.from_numpy(frame.features))
    p = poses[keep].copy()
    p[1:] = poses[0]
    return torch.cat(rows), keep, p


def fuse_decode_runtime(model, engine, x: torch.Tensor, sub: FeatureBatch, poses: np.ndarray) -> dict:
    """The ego's fusion + decoder on features already in its frame: in onnxruntime when its engine
    holds an agent pack (CAVs beyond the communication range left out, as ``fuse`` zeroes them),
    else the torch model's own ``fuse`` and ``decode``."""
    if engine.agent is None:
        return model.decode(model.fuse(x, sub, poses))
    keep = model.in_range(sub.lidar_pose.numpy(), sub.record_len)
    out = engine.fuse_decode(np.ascontiguousarray(x[keep].numpy(), dtype=np.float32))
    return {k: torch.from_numpy(v) for k, v in out.items()}


def _scored_egos(names: list[str], egos: Sequence[str] | None) -> list[str]:
    """The egos to score (default: every agent); each must be an agent of the evaluation."""
    if len(names) < 2:
        raise ValueError(
            f"the heterogeneous evaluation needs at least two agents (one ego and the models of its neighbours), got {names}"
        )
    egos = list(names if egos is None else egos)
    unknown = [e for e in egos if e not in names]
    if unknown or not egos:
        raise ValueError(
            f"ego {unknown[0] if unknown else '(none)'!r} is not an agent of the evaluation ({', '.join(names)})"
        )
    return egos


def _rows(
    setting: HeteroSetting, names: list[str], settings: Sequence[str], variants: dict[str, HeteroSetting] | None
) -> list[tuple[str, HeteroSetting, str]]:
    """(row label, its setting, its mode) for every row; models and pairs put in eval mode."""
    rows = [(st, setting, st) for st in settings]
    for label, v in (variants or {}).items():
        if list(v.agents) != names:
            raise ValueError(f"variant {label!r} has agents {list(v.agents)}, the evaluation has {names}")
        rows.append((f"STAMP ({label})", v, "STAMP"))
    for m in setting.agents.values():
        m.eval()
    for _, st_setting, _ in rows:
        for g in st_setting.pairs.values():
            for p in g.values():
                p.eval()
    return rows


def _score_runtime_row(
    model,
    acc: dict,
    st_setting: HeteroSetting,
    feats: dict,
    ego: str,
    types: list[str],
    batch,
    poses: dict,
    sigmas: Sequence[float],
    memo: dict,
) -> None:
    """A STAMP row through the engines: the message carries the noisy pose, so it is assembled per noise level."""
    for s in sigmas:
        x, keep, p = assemble_runtime(st_setting, feats, ego, types, poses[s], memo)
        sub = FeatureBatch.of_agents(batch, keep)
        out = fuse_decode_runtime(model, st_setting.engines[ego], x, sub, p)
        model.update_metric(acc[s], model.predict(out), sub)


def _score_torch_row(
    model,
    acc: dict,
    st_setting: HeteroSetting,
    feats: dict,
    ego: str,
    types: list[str],
    mode: str,
    batch,
    poses: dict,
    sigmas: Sequence[float],
    memo: dict,
) -> None:
    """A row in torch: assembled once, fused at every noise level (once for a lone ego)."""
    x, keep = assemble(st_setting, feats, ego, types, mode, memo)
    sub = FeatureBatch.of_agents(batch, keep)
    for s in sigmas:
        if mode == "non-collab" and s != sigmas[0]:
            continue  # noise does not touch a lone ego
        p = poses[s][keep]
        out = model.decode(model.fuse(x, sub, p))
        model.update_metric(acc[s], model.predict(out), sub)


def _score_scene(
    si: int,
    scene,
    setting: HeteroSetting,
    names: list[str],
    egos: list[str],
    rows: list,
    sigmas: Sequence[float],
    seed: int,
    accs: dict,
) -> None:
    """Every row's metrics of every ego updated with scene ``si`` (every model encodes it once)."""
    batch = collate_scenes([scene])
    feats = {n: setting.agents[n].encode(batch) for n in names}  # every model on every CAV's sensors
    poses = {s: noisy_poses(batch, PoseNoise(s, seed=seed)) for s in sigmas}
    memos = {row: {} for row, _, _ in rows}  # what each sender sent, for every ego of this scene
    for ego in egos:
        model = setting.agents[ego]
        types = assign_types(names, ego, scene.num_agents, si)
        for row, st_setting, mode in rows:
            acc = {s: accs[s][row][ego] for s in sigmas}
            if mode == "STAMP" and st_setting.engines:
                _score_runtime_row(model, acc, st_setting, feats, ego, types, batch, poses, sigmas, memos[row])
            else:
                _score_torch_row(model, acc, st_setting, feats, ego, types, mode, batch, poses, sigmas, memos[row])


@torch.no_grad()
def evaluate_hetero(
    setting: HeteroSetting,
    scenes: Sequence,
    sigmas: Sequence[float] = (0.0, 0.2, 0.4),
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
    settings: Sequence[str] = SETTINGS,
    variants: dict[str, HeteroSetting] | None = None,
    egos: Sequence[str] | None = None,
) -> dict:
    """``{sigma: {row: {agent: metrics}}}`` on ``scenes``.

    Rows are ``settings``, then one ``STAMP (label)`` row per entry of
    ``variants`` (other pairs for the same agents, e.g. a loss ablation); every
    model encodes each scene once for all rows. Every agent of the setting
    runs on the CAVs; ``egos`` (default: all of them) are the ones scored.
    """
    names = list(setting.agents)
    egos = _scored_egos(names, egos)
    rows = _rows(setting, names, settings, variants)
    accs = {s: {row: {n: setting.agents[n].metric() for n in egos} for row, _, _ in rows} for s in sigmas}
    for si in range(len(scenes)):
        _score_scene(si, scenes[si], setting, names, egos, rows, sigmas, seed, accs)
        if progress:
            progress(1)
    result: dict = {}
    for s in sigmas:
        result[f"sigma={s}"] = {}
        for row, _, mode in rows:
            src = accs[sigmas[0]][row] if mode == "non-collab" else accs[s][row]
            result[f"sigma={s}"][row] = {n: plain_metrics(src[n].compute()) for n in egos}
    return result
