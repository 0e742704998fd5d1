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

Time and pose: a setting may bring each message forward from its capture time
to the ego's frame time (``compensate``, from the sender's previous capture:
:mod:`stamp_deploy.runtime.motion`) and correct its pose against the ego's own
view (``correct``: :mod:`stamp_deploy.runtime.alignment`), in protocol space
between adapter and reverter, with the code the engine runs. A scene of a
sequence carries its clocks as a :class:`Moment` (:mod:`.latency` makes them).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch

from ..geometry.pose import PoseNoise, relative_transform
from ..geometry.warp import resize_features
from ..models.agent import FeatureBatch
from ..models.runner import noisy_poses, plain_metrics
from ..runtime.alignment import corrector
from ..runtime.codecs import DTYPE_CODECS
from ..runtime.motion import compensate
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
    "Moment",
    "Assembly",
    "assembly",
    "corrected_poses",
    "correction_error",
]

SETTINGS = ("non-collab", "collab w/o CFA", "STAMP")


@dataclass(frozen=True)
class Group:
    """A collaboration group: a protocol and its members, each with its own pair."""

    name: str
    protocol: str
    members: tuple[str, ...]


@dataclass(frozen=True)
class Moment:
    """The clocks of a scene cut from a sequence: ``at`` the ego's frame time, ``times`` (A,) each CAV's capture
    time, and each CAV's previous capture: ``previous`` {model name: (A, C, H, W) features}, ``previous_times`` (A,)
    and ``previous_poses`` (A, 6), the pose its header carried. Seconds."""

    at: float
    times: np.ndarray
    previous: dict
    previous_times: np.ndarray
    previous_poses: np.ndarray


@dataclass
class Assembly:
    """What the ego fuses in one setting: ``x`` the features (ego first), ``keep`` the CAVs they come from, and,
    for STAMP, the protocol map each message carried into its reverter (None for the ego) and the ego's own
    protocol feature per group, for the pose correction."""

    x: torch.Tensor
    keep: list[int]
    protocols: list = field(default_factory=list)
    own: dict = field(default_factory=dict)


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
    # Time and pose: bring each message forward to the ego's frame time (needs a Moment with the senders'
    # previous captures), and correct each message's pose against the ego's own view.
    compensate: bool = False
    correct: bool = False
    # With ``correct``: each corrected message's registration error before and after (:func:`correction_error`)
    # is appended here, with its noise level, when this is a list.
    correction_log: list | None = None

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
    """The features the ego fuses in ``mode`` (one of SETTINGS) and which CAVs they come from (see
    :func:`assembly`)."""
    built = assembly(setting, feats, ego, types, mode, memo)
    return built.x, built.keep


def assembly(
    setting: HeteroSetting,
    feats: dict,
    ego: str,
    types: list[str],
    mode: str,
    memo: dict | None = None,
    moment: Moment | None = None,
    poses: np.ndarray | None = None,
) -> Assembly:
    """The :class:`Assembly` the ego fuses in ``mode`` (one of SETTINGS).

    ``feats[name]`` holds every CAV's feature as computed by model ``name``;
    CAV k runs model ``types[k]``. ``memo`` (one dict per scene and setting)
    keeps each sender's adapted feature for the other egos of the scene. With
    ``setting.compensate`` and a ``moment``, each message is brought forward to
    the ego's frame time from its sender's previous capture (``poses``: what the
    current captures' headers carry).
    """
    memo = {} if memo is None else memo
    own = feats[ego][0:1]
    if mode == "non-collab":
        return Assembly(own, [0], [None])
    if mode not in SETTINGS:
        raise ValueError(f"unknown setting {mode!r}; expected one of {SETTINGS}")
    target = setting.agents[ego].feature_spec
    out = Assembly(own, [0], [None])
    rows = [own]
    for k in range(1, len(types)):
        t = types[k]
        f = feats[t][k : k + 1]
        if mode == "collab w/o CFA":
            rows.append(resize_features(f, setting.agents[t].feature_spec, target))
            out.protocols.append(None)
        else:
            g = setting.shared_group(ego, t)
            if g is None:
                continue  # no common group: this neighbour's message is not for the ego
            key = (g.name, t, k)
            if key not in memo:
                memo[key] = _message(setting, g.name, t, k, f, moment, poses)
            rows.append(setting.pairs[g.name][ego].reverter(memo[key]))
            out.protocols.append((g.name, memo[key][0]))
            if setting.correct and g.name not in out.own:
                out.own[g.name] = setting.pairs[g.name][ego].adapter(own)[0].detach().numpy()
        out.keep.append(k)
    out.x = torch.cat(rows)
    return out


def _message(setting: HeteroSetting, group: str, t: str, k: int, f: torch.Tensor, moment, poses) -> torch.Tensor:
    """CAV k's protocol feature as the ego reverts it: adapted, and brought forward when the setting compensates."""
    pair = setting.pairs[group][t]
    protocol = pair.adapter(f)
    if not setting.compensate or moment is None:
        return protocol
    before = pair.adapter(moment.previous[t][k : k + 1])[0].detach().numpy()
    previous = (before, moment.previous_poses[k], float(moment.previous_times[k]))
    moved, _ = compensate(
        protocol[0].detach().numpy(), poses[k], float(moment.times[k]), previous, moment.at, pair.protocol
    )
    return torch.from_numpy(np.ascontiguousarray(moved))[None]


def corrected_poses(
    setting: HeteroSetting, built: Assembly, poses: np.ndarray, clean: np.ndarray | None = None, sigma: float = 0.0
) -> np.ndarray:
    """``poses`` of the kept CAVs (ego first) with each message's pose corrected against the ego's own protocol
    view (:func:`stamp_deploy.runtime.alignment.correct_pose`): the poses the ego's fusion warps by. With the
    ``clean`` poses and a ``setting.correction_log``, each message's :func:`correction_error` is logged."""
    out = poses.copy()
    correctors = {}
    for i, carried in enumerate(built.protocols):
        if carried is None:
            continue
        group, protocol = carried
        spec = next(iter(setting.pairs[group].values())).protocol
        if group not in correctors:
            correctors[group] = corrector(built.own[group], spec)
        c = correctors[group].correct(protocol.detach().numpy(), poses[i], poses[0])
        out[i] = c.pose
        if clean is not None and setting.correction_log is not None:
            before = correction_error(poses[i], poses[0], clean[i], clean[0], spec)
            after = correction_error(out[i], poses[0], clean[i], clean[0], spec)
            setting.correction_log.append({"sigma": sigma, "reason": c.reason, "before": before, "after": after})
    return out


def correction_error(sender, ego, true_sender, true_ego, spec) -> dict:
    """How far a message warped from ``sender`` into ``ego`` lands from where it belongs (the true poses): the mean
    displacement of a 9 x 9 lattice over the ego's grid, in metres, and the heading error, in degrees."""
    wrong = relative_transform(np.asarray(sender, float), np.asarray(ego, float))
    right = relative_transform(np.asarray(true_sender, float), np.asarray(true_ego, float))
    d = wrong @ np.linalg.inv(right)
    xs = np.linspace(spec.x_min, spec.x_max, 9)
    ys = np.linspace(spec.y_min, spec.y_max, 9)
    cells = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    moved = cells @ d[:2, :2].T + d[:2, 3]
    return {
        "m": float(np.linalg.norm(moved - cells, axis=1).mean()),
        "deg": float(abs(np.degrees(np.arctan2(d[1, 0], d[0, 0])))),
    }


def assemble_runtime(
    setting: HeteroSetting,
    feats: dict,
    ego: str,
    types: list[str],
    poses: np.ndarray,
    memo: dict | None = None,
    moment: Moment | None = None,
):
    """STAMP through the engines: (features already in the ego frame, CAVs, poses for ``fuse``).

    Each neighbour's engine turns its feature into a wire message carrying its
    (noisy) pose and capture time, in the setting's codec and byte budget; the ego's engine reverts it and warps
    it into the ego's frame, bringing it forward to the ego's frame time (``setting.compensate``: the senders'
    previous captures, from ``moment``, reach the ego's engine in the frame before) and correcting its pose
    against the ego's own map (``setting.correct``). ``fuse`` then gets the ego's pose for those rows, so its own
    warp is the identity. ``memo`` (one dict per scene and setting) keeps each sent message for the other egos of
    the scene.
    """
    memo = {} if memo is None else memo
    wires, before, keep = [], [], [0]
    for k in range(1, len(types)):
        g = setting.shared_group(ego, types[k])
        if g is None:
            continue
        at = 0.0 if moment is None else float(moment.times[k])
        wires.append(_wire(setting, memo, g.name, types[k], k, feats[types[k]][k : k + 1], poses[k], at))
        if setting.compensate and moment is not None:
            earlier = moment.previous[types[k]][k : k + 1]
            then = float(moment.previous_times[k])
            before.append(_wire(setting, memo, g.name, types[k], k, earlier, moment.previous_poses[k], then))
        keep.append(k)
    rows = [feats[ego][0:1]]
    if wires:  # the ego's one receive call for the frame, as a vehicle makes it
        engine = setting.engines[ego]
        engine.forget()
        engine.compensate_motion, engine.correct_poses = setting.compensate, setting.correct
        at = None if moment is None else moment.at
        if before:
            _received(engine, ego, before, poses[0], at)  # the frame before: the senders' previous messages
        own = feats[ego][0:1].numpy() if setting.correct else None
        rows.append(torch.from_numpy(_received(engine, ego, wires, poses[0], at, own).features))
    p = poses[keep].copy()
    p[1:] = poses[0]
    return torch.cat(rows), keep, p


def _wire(setting: HeteroSetting, memo: dict, group: str, t: str, k: int, f: torch.Tensor, pose, at: float) -> bytes:
    """CAV k's message (its model ``t``, its feature ``f``, its header's pose and capture time), sent once a scene."""
    key = (group, t, k, tuple(pose), at)
    if key not in memo:
        sent = setting.engines[t].broadcast(
            group,
            f.detach().numpy(),
            sender=f"cav-{k}",
            pose=pose,
            timestamp=at,
            codec=setting.codec or DTYPE_CODECS[setting.wire_dtype],
            budget_bytes=setting.budget_bytes,
        )
        if setting.wire_log is not None:
            setting.wire_log.append(sent.encoding)
        memo[key] = sent.wire
    return memo[key]


def _received(engine, ego: str, wires: list, pose, at, own=None):
    frame = engine.receive(wires, pose, now=at, at=at, own=own)
    if frame.refused:
        raise RuntimeError(f"the engine of {ego} refused a message of the evaluation: {frame.refused[0].text}")
    return frame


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


@dataclass
class _Scene:
    """One scene as every row of every ego scores it: the batch, every model's features of every CAV, the poses per
    noise level and, for a scene of a sequence, its :class:`Moment`."""

    index: int
    batch: object
    feats: dict
    poses: dict
    moment: Moment | None = None


def _score_runtime_row(model, acc: dict, st_setting: HeteroSetting, scene: _Scene, ego: str, types, sigmas, memo):
    """A STAMP row through the engines: the message carries the noisy pose, so it is assembled per noise level."""
    for s in sigmas:
        x, keep, p = assemble_runtime(st_setting, scene.feats, ego, types, scene.poses[s], memo, scene.moment)
        sub = FeatureBatch.of_agents(scene.batch, keep)
        out = fuse_decode_runtime(model, st_setting.engines[ego], x, sub, p)
        model.update_metric(acc[s], model.predict(out), sub)


def _score_torch_row(model, acc: dict, st_setting: HeteroSetting, scene: _Scene, ego: str, types, mode, sigmas, memo):
    """A row in torch: assembled once, fused at every noise level (once for a lone ego); a row that brings messages
    forward is assembled per noise level (the motion is estimated between poses its headers carry), and one that
    corrects poses corrects them per noise level."""
    built = None
    for s in sigmas:
        if mode == "non-collab" and s != sigmas[0]:
            continue  # noise does not touch a lone ego
        if built is None or (st_setting.compensate and scene.moment is not None):
            at_sigma = memo.setdefault(("sigma", s), {}) if st_setting.compensate else memo
            built = assembly(st_setting, scene.feats, ego, types, mode, at_sigma, scene.moment, scene.poses[s])
            sub = FeatureBatch.of_agents(scene.batch, built.keep)
        p = scene.poses[s][built.keep]
        if st_setting.correct and mode == "STAMP":
            p = corrected_poses(st_setting, built, p, scene.batch.lidar_pose.numpy()[built.keep], s)
        out = model.decode(model.fuse(built.x, sub, p))
        model.update_metric(acc[s], model.predict(out), sub)


def _score_scene(scene: _Scene, setting: HeteroSetting, names, egos, rows, sigmas, accs: dict) -> None:
    """Every row's metrics of every ego updated with one scene."""
    memos = {row: {} for row, _, _ in rows}  # what each sender sent, for every ego of this scene
    for ego in egos:
        model = setting.agents[ego]
        types = assign_types(names, ego, len(scene.batch.scenes[0].agents), scene.index)
        for row, st_setting, mode in rows:
            acc = {s: accs[s][row][ego] for s in sigmas}
            if mode == "STAMP" and st_setting.engines:
                _score_runtime_row(model, acc, st_setting, scene, ego, types, sigmas, memos[row])
            else:
                _score_torch_row(model, acc, st_setting, scene, ego, types, mode, sigmas, memos[row])


def encoded(setting: HeteroSetting, scene, names, index: int, sigmas, seed: int, moment=None) -> _Scene:
    """Scene ``index`` encoded by every model (every CAV's sensors), with its poses at every noise level."""
    batch = collate_scenes([scene])
    feats = {n: setting.agents[n].encode(batch) for n in names}
    poses = {s: noisy_poses(batch, PoseNoise(s, seed=seed)) for s in sigmas}
    return _Scene(index, batch, feats, poses, moment)


def _start(setting: HeteroSetting, settings, variants, egos, sigmas):
    """(agent names, egos scored, rows, metric accumulators {sigma: {row: {ego: metric}}})."""
    names = list(setting.agents)
    egos = _scored_egos(names, egos)
    rows = _rows(setting, names, settings, variants)
    return names, egos, rows, _accumulators(setting, rows, egos, sigmas)


def _accumulators(setting: HeteroSetting, rows, egos, sigmas) -> dict:
    """Fresh metric accumulators ``{sigma: {row: {ego: metric}}}``."""
    return {s: {row: {n: setting.agents[n].metric() for n in egos} for row, _, _ in rows} for s in sigmas}


def _result(rows, egos, sigmas, accs) -> dict:
    """``{"sigma=S": {row: {ego: metrics}}}``: a lone ego's row is the same at every noise level."""
    result: dict = {}
    for s in sigmas:
        result[f"sigma={s}"] = {}
        for row, _, mode in rows:
            src = accs[sigmas[0]][row] if mode == "non-collab" else accs[s][row]
            result[f"sigma={s}"][row] = {n: plain_metrics(src[n].compute()) for n in egos}
    return result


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
    names, egos, rows, accs = _start(setting, settings, variants, egos, sigmas)
    for si in range(len(scenes)):
        _score_scene(encoded(setting, scenes[si], names, si, sigmas, seed), setting, names, egos, rows, sigmas, accs)
        if progress:
            progress(1)
    return _result(rows, egos, sigmas, accs)
