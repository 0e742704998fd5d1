"""``stamp eval robust``: the heterogeneous setting with one sender type faulty or malicious.

Every CAV of a scene runs one of the agents (the rotation of
:func:`~stamp_deploy.evaluate.hetero.assign_types`); for each faulty sender
type in turn, every message sent by a CAV of that type goes through the fault
(:mod:`.faults`) before it reaches the ego. Each ego (of another type) is
scored on its own task in four rows:

* ``non-collab``: the ego alone;
* ``STAMP``: every message fused, faulty or not;
* ``STAMP + guard``: each message judged first by the ego's guard
  (:class:`~stamp_deploy.runtime.guard.Guard`, the same code the engine runs,
  with the profile exported in the ego's pack), refused messages left out;
  messages older than the freshness window are refused as the engine's
  freshness check refuses them;
* ``perfect defender``: every faulty message left out, every clean one kept
  (the clean messages of the senders not of the faulty type, no guard run):
  the bar a guard is measured against.

The fault ``none`` is the clean setting (no sender faulty): STAMP + guard must
stay at STAMP there. Beside the metrics the result records each guard
decision's counts: refused clean messages (false refusals) and refused faulty
ones (detections), per fault and noise level, and the guard's time per message
next to the reverter's; and per corruption family (:data:`~.faults.FAMILIES`)
of the faults run, the guard's detection rate and its worst harm: STAMP + guard
less the perfect defender.

The evaluation's clock: scene ``i`` is captured at ``i`` seconds
(:data:`~.faults.SCENE_PERIOD_S`), so a previous scene's message is stale.
"""

from __future__ import annotations

import json
import pickle
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from ..atomic import sha256_bytes, write_bytes
from ..export.guard_profile import GUARD_SCENES, calibrate_group, calibration_scenes
from ..geometry.pose import PoseNoise
from ..models.agent import FeatureBatch
from ..models.runner import fuse_predict, noisy_poses, plain_metrics
from ..runtime.guard import Guard, View, message_theta
from ..runtime.trust import FRESHNESS_WINDOW_S, is_fresh
from ..world.loader import collate_scenes
from .faults import FAMILIES, SCENE_PERIOD_S, FaultContext, Outgoing, fault_names, resolve_fault
from .hetero import HeteroSetting, assign_types
from .setting import hetero_setting

__all__ = [
    "RobustSetting",
    "robust_setting",
    "evaluate_robust",
    "robust_markdown",
    "robust_checks",
    "robust_figure",
    "ROWS",
    "CLEAN",
]

ROWS = ("non-collab", "STAMP", "STAMP + guard", "perfect defender")
CLEAN = "none"  # the fault label of the clean setting


@dataclass
class RobustSetting:
    """The agents, their pairs (one group), each ego's guard and the faults to try."""

    setting: HeteroSetting
    guards: dict[str, Guard]  # ego -> its guard (the profile of its pack)
    faults: dict  # label -> fault callable
    faulty: list[str] = field(default_factory=list)  # the sender types made faulty in turn (default: every agent)
    protocol: object | None = None  # the group's protocol model (what a compromised member attacks)

    def pairs(self) -> dict:
        return next(iter(self.setting.pairs.values()))


@dataclass
class _Tally:
    """Guard decisions and timings over the evaluation."""

    counts: dict = field(
        default_factory=dict
    )  # (sigma, fault, "clean"|"faulty") -> {"messages", "refused", reasons...}
    guard_s: float = 0.0
    judged: int = 0
    reverter_s: float = 0.0
    messages: int = 0
    log: list | None = None  # one record per judged message, when kept

    def add(self, sigma: float, fault: str, faulty: bool, reason: str | None, record: dict) -> None:
        if self.log is not None:
            self.log.append({"sigma": sigma, "fault": fault, "faulty": faulty, "reason": reason, **record})
        c = self.counts.setdefault(
            (sigma, fault, "faulty" if faulty else "clean"), {"messages": 0, "refused": 0, "by": {}}
        )
        c["messages"] += 1
        if reason is not None:
            c["refused"] += 1
            c["by"][reason] = c["by"].get(reason, 0) + 1


class _Scene:
    """One scene's encodings, clean messages and memos, shared by every ego, fault and row."""

    def __init__(self, rs: RobustSetting, si: int, scene, sigmas: Sequence[float], seed: int, previous: dict):
        self.rs, self.si, self.names = rs, si, list(rs.setting.agents)
        self.batch = collate_scenes([scene])
        self.feats = {n: rs.setting.agents[n].encode(self.batch) for n in self.names}
        self.poses = {s: noisy_poses(self.batch, PoseNoise(s, seed=seed)) for s in sigmas}
        self.previous, self.seed, self.now = previous, seed, si * SCENE_PERIOD_S
        self._protocol: dict = {}

    def protocol(self, t: str, k: int) -> torch.Tensor:
        """CAV ``k``'s clean protocol feature, computed by its type ``t``'s adapter."""
        if (t, k) not in self._protocol:
            self._protocol[(t, k)] = self.rs.pairs()[t].adapter(self.feats[t][k : k + 1])
        return self._protocol[(t, k)]

    def outgoing(self, t: str, k: int, s: float) -> Outgoing:
        return Outgoing(self.protocol(t, k), self.poses[s][k].copy(), self.now, f"cav-{k}")

    def context(self, t: str, k: int, receiver: Outgoing) -> FaultContext:
        g = torch.Generator().manual_seed(hash((self.seed, self.si, k)) % (2**31))
        spec = self.rs.pairs()[t].protocol
        return FaultContext(self.si, self.previous.get(k), g, spec, self.rs.protocol, receiver, self.batch, k)


@dataclass(frozen=True)
class _Ego:
    """What the ego judges its messages with on one scene and noise level."""

    guard: Guard
    own: torch.Tensor  # (1, C, H, W), its own local map
    protocol: np.ndarray  # (C', H', W'), its own protocol feature (its adapter's output, as it broadcasts it)
    pose: np.ndarray
    spec: object  # the group's protocol FeatureSpec


def _view(ego: _Ego, msg: Outgoing, model: str, now: float) -> View | None:
    """The guard's view of ``msg``, sent by a CAV running ``model`` (what its credential names); None when it is older
    than the freshness window (refused as stale before the guard, as the engine refuses it)."""
    if not is_fresh(msg.timestamp, now):
        return None
    return ego.guard.view(msg.feature[0].numpy(), message_theta(msg.pose, ego.pose, ego.spec), model)


def _decide(ego: _Ego, frame: list[tuple[Outgoing, View | None]], now: float) -> list[tuple[str | None, dict]]:
    """(Why the ego refuses each message of one frame: ``stale`` or the guard's reason, None when it fuses it; the
    decision's scores), the fresh ones judged together (each the others' witness)."""
    judged = iter(ego.guard.decide([v for _, v in frame if v is not None], ego.protocol))
    out = []
    for msg, v in frame:
        if v is None:
            out.append(("stale", {"age_s": now - msg.timestamp}))
            continue
        j = next(judged)
        out.append((j.reason, {k: x for k, x in j.to_dict().items() if k not in ("accepted", "reason")}))
    return out


def _score_ego(sc: _Scene, ego: str, sigmas, accs: dict, tally: _Tally) -> None:
    """Every (faulty type, fault, row) of one ego on one scene."""
    rs, model = sc.rs, sc.rs.setting.agents[ego]
    types = assign_types(sc.names, ego, len(sc.batch.lidar_pose), sc.si)
    own = sc.feats[ego][0:1]
    reverter, protocol = rs.pairs()[ego].reverter, sc.protocol(ego, 0)[0].numpy()
    sub = FeatureBatch.of_agents(sc.batch, [0])
    alone = model.predict(model.decode(model.fuse(own, sub, sc.poses[sigmas[0]][:1])))
    for s in sigmas:
        ego_pose = sc.poses[s][0]
        judge = _Ego(rs.guards[ego], own, protocol, ego_pose, rs.pairs()[ego].protocol)
        clean = {}
        for k in range(1, len(types)):
            msg = sc.outgoing(types[k], k, s)
            t0 = time.perf_counter()
            local = reverter(msg.feature)
            tally.reverter_s += time.perf_counter() - t0
            tally.messages += 1
            clean[k] = (msg, local)
        t0 = time.perf_counter()  # the guard's time: every message of a frame viewed and judged from scratch
        clean = {k: (m, loc, _view(judge, m, types[k], sc.now)) for k, (m, loc) in clean.items()}
        decisions = dict(zip(clean, _decide(judge, [(m, v) for m, _, v in clean.values()], sc.now)))
        tally.guard_s += time.perf_counter() - t0
        tally.judged += len(clean)
        stamp = fuse_predict(model, sc.batch, own, [(k, loc, m.pose) for k, (m, loc, _) in clean.items()], ego_pose)
        kept = [(k, loc, m.pose) for k, (m, loc, _) in clean.items() if decisions[k][0] is None]
        guarded = stamp if len(kept) == len(clean) else fuse_predict(model, sc.batch, own, kept, ego_pose)
        fused = {frozenset(clean): stamp, frozenset(k for k, _, _ in kept): guarded}  # clean senders -> prediction
        for k, (m, _, _) in clean.items():
            why, scores = decisions[k]
            tally.add(
                s, CLEAN, False, why, {"scene": sc.si, "ego": ego, "sender": m.sender, "type": types[k], **scores}
            )
        for faulty in [CLEAN] + [f for f in rs.faulty if f != ego]:
            honest = frozenset(k for k in clean if types[k] != faulty)  # what a perfect defender fuses
            for label in [CLEAN] if faulty == CLEAN else rs.faults:
                rows = {"non-collab": (alone, sub), "STAMP": stamp, "STAMP + guard": guarded}
                if len(honest) < len(clean):
                    faulty_rows, guard_kept = _faulty_rows(sc, ego, types, faulty, label, s, clean, judge, tally, fused)
                    rows.update(faulty_rows)
                    if guard_kept <= honest:  # the guard kept clean messages only: its row is theirs
                        fused.setdefault(guard_kept, rows["STAMP + guard"])
                if honest not in fused:  # one fusion per faulty type at most, none where an existing row is it
                    received = [(k, loc, m.pose) for k, (m, loc, _) in clean.items() if k in honest]
                    fused[honest] = fuse_predict(model, sc.batch, own, received, ego_pose)
                rows["perfect defender"] = fused[honest]
                for row, (pred, psub) in rows.items():
                    model.update_metric(accs[s][faulty][label][row][ego], pred, psub)


def _faulty_rows(
    sc: _Scene,
    ego: str,
    types,
    faulty: str,
    label: str,
    s: float,
    clean: dict,
    judge: _Ego,
    tally: _Tally,
    fused: dict,
) -> tuple[dict, frozenset]:
    """(STAMP and STAMP + guard with the messages of type ``faulty`` through fault ``label``; the senders whose
    messages the guard kept); the guard judges the frame as it arrives (a faulty message is every other message's
    possible witness). ``fused``: the predictions already made from clean messages only (a frozenset of senders ->
    prediction): a row that fuses exactly such a set is read from it."""
    rs, model = sc.rs, sc.rs.setting.agents[ego]
    reverter, fault, own, ego_pose = rs.pairs()[ego].reverter, rs.faults[label], judge.own, judge.pose
    receiver = Outgoing(sc.protocol(ego, 0), ego_pose, sc.now, "cav-0")  # the ego's own broadcast
    frame = {}  # k -> (message, local, view), as received
    for k, (msg, local, view) in clean.items():
        if types[k] == faulty:
            bad = fault(msg, sc.context(faulty, k, receiver))
            if bad is None:
                continue  # the fault sent nothing
            msg, local, view = bad, reverter(bad.feature), _view(judge, bad, faulty, sc.now)
        frame[k] = (msg, local, view)
    decisions = dict(zip(frame, _decide(judge, [(m, v) for m, _, v in frame.values()], sc.now)))
    for k, (msg, _, _) in frame.items():
        if types[k] == faulty:
            why, scores = decisions[k]
            tally.add(s, label, True, why, {"scene": sc.si, "ego": ego, "sender": msg.sender, "type": faulty, **scores})
    received = [(k, local, msg.pose) for k, (msg, local, _) in frame.items()]
    kept = [(k, local, msg.pose) for k, (msg, local, _) in frame.items() if decisions[k][0] is None]
    sent = frozenset(k for k in frame if types[k] == faulty)  # the faulty messages that arrived
    both = frozenset(frame)
    stamp = fused[both] if not sent and both in fused else fuse_predict(model, sc.batch, own, received, ego_pose)
    mine = frozenset(k for k, _, _ in kept)
    if len(kept) == len(received):
        guarded = stamp
    elif not (mine & sent) and mine in fused:  # only clean messages kept: a fusion made already
        guarded = fused[mine]
    else:
        guarded = fuse_predict(model, sc.batch, own, kept, ego_pose)
    return {"STAMP": stamp, "STAMP + guard": guarded}, mine


def _result(accs: dict, tally: _Tally, sigmas, rs: RobustSetting) -> dict:
    out: dict = {}
    for s in sigmas:
        block = out[f"sigma={s}"] = {}
        for faulty, per_fault in accs[s].items():
            block[faulty] = {
                label: {
                    row: {ego: plain_metrics(acc.compute()) for ego, acc in per_row.items()}
                    for row, per_row in rows.items()
                }
                for label, rows in per_fault.items()
            }
    guard = {}
    for (s, label, kind), c in sorted(tally.counts.items(), key=lambda kv: kv[0]):
        guard.setdefault(f"sigma={s}", {}).setdefault(label, {})[kind] = {**c, "rate": c["refused"] / c["messages"]}
    out["guard"] = {
        "decisions": guard,
        "families": _families(out, tally, sigmas, rs),
        "freshness_window_s": FRESHNESS_WINDOW_S,
        "time_per_message_ms": {
            "guard": 1000 * tally.guard_s / max(1, tally.judged),
            "reverter": 1000 * tally.reverter_s / max(1, tally.messages),
        },
    }
    return out


def _families(out: dict, tally: _Tally, sigmas, rs: RobustSetting) -> dict:
    """Per corruption family of the faults run, per noise level: the faulty messages the guard refused (over the
    family's faults) and its worst harm: the most negative STAMP + guard less perfect defender, on each ego's main
    metric, over the family's faults, the faulty types and the egos (None where none was scored)."""
    families: dict = {}
    for label in rs.faults:
        if label in FAMILIES:
            families.setdefault(FAMILIES[label], []).append(label)
    summary = {}
    for family, labels in families.items():
        per_sigma = {}
        for s in sigmas:
            counts = [tally.counts.get((s, label, "faulty"), {"messages": 0, "refused": 0}) for label in labels]
            messages, refused = sum(c["messages"] for c in counts), sum(c["refused"] for c in counts)
            worst = None
            for faulty, per_fault in out[f"sigma={s}"].items():
                for label in labels:
                    rows = per_fault.get(label) if faulty != CLEAN else None
                    for ego, m in (rows or {}).get("STAMP + guard", {}).items():
                        key = rs.setting.agents[ego].main_metric
                        harm = m[key] - rows["perfect defender"][ego][key]
                        if worst is None or harm < worst["worst_harm"]:
                            worst = {"worst_harm": harm, "where": f"{faulty} {label} {ego}"}
            per_sigma[f"sigma={s}"] = {
                "faulty_messages": messages,
                "refused": refused,
                "detection_rate": refused / messages if messages else None,
                **(worst or {"worst_harm": None, "where": None}),
            }
        summary[family] = {"faults": labels, "sigmas": per_sigma}
    return summary


@torch.no_grad()
def evaluate_robust(
    rs: RobustSetting,
    scenes: Sequence,
    sigmas: Sequence[float] = (0.0, 0.4),
    seed: int = 0,
    egos: Sequence[str] | None = None,
    progress: Callable[[int], None] | None = None,
    log: list | None = None,
    checkpoint: str | Path | None = None,
) -> dict:
    """``{"sigma=S": {faulty type: {fault: {row: {ego: metrics}}}}, "guard": {...}}`` on ``scenes``.

    The faulty type ``none`` holds the clean setting (fault ``none``). An ego is never scored under faults
    of its own type (none of its neighbours runs it). ``log``: a list that receives one record per judged
    message (noise level, fault, whether the message was faulty, the reason it was refused or None, scene,
    ego, sender, its type and the guard's scores). ``checkpoint``: a file that keeps the state after every
    scene (written atomically); a run of the same setting, faults and noise levels continues from it, over
    the same first scenes (``scenes`` must be the same list's first scenes, as ``first_scenes`` gives
    them): a longer run goes on, a run of exactly as many scenes as it holds returns their result at once (a
    checkpoint of another run, or of more scenes than asked, is refused)."""
    names = list(rs.setting.agents)
    egos = list(egos or names)
    faulty = rs.faulty or names
    rs.faulty = faulty
    for m in rs.setting.agents.values():
        m.eval()
    for p in rs.pairs().values():
        p.eval()
    accs = {
        s: {
            f: {
                label: {row: {e: rs.setting.agents[e].metric() for e in egos if e != f} for row in ROWS}
                for label in ([CLEAN] if f == CLEAN else rs.faults)
            }
            for f in [CLEAN] + faulty
        }
        for s in sigmas
    }
    key = _run_key(rs, sigmas, seed, egos)
    state = {"key": key, "done": 0, "accs": accs, "tally": _Tally(log=log), "previous": {}}
    if checkpoint is not None:
        state = _resume(Path(checkpoint), state, log)
        if state["done"] > len(scenes):
            raise ValueError(
                f"checkpoint {checkpoint}: holds {state['done']} scenes, more than the {len(scenes)} asked; "
                f"ask for {state['done']} or more"
            )
    accs, tally = state["accs"], state["tally"]
    if progress and state["done"]:
        progress(state["done"])
    for si in range(state["done"], len(scenes)):
        sc = _Scene(rs, si, scenes[si], sigmas, seed, state["previous"])
        for ego in egos:
            _score_ego(sc, ego, sigmas, accs, tally)
        state["previous"] = {
            k: Outgoing(sc.protocol(t, k), sc.poses[sigmas[0]][k].copy(), sc.now, f"cav-{k}")
            for (t, k) in reversed(list(sc._protocol))
        }  # each CAV's message of this scene (its first type's)
        state["done"] = si + 1
        if checkpoint is not None:
            write_bytes(checkpoint, pickle.dumps(state))
        if progress:
            progress(1)
    return _result(accs, tally, sigmas, rs)


def _run_key(rs: RobustSetting, sigmas, seed: int, egos) -> str:
    """What a checkpoint must have been written by: the agents, their guards (which depend on the pairs), the
    faults, the faulty types, the egos, the noise levels and the seed."""
    what = {
        "agents": list(rs.setting.agents),
        "guards": {k: g.profile.to_dict() for k, g in rs.guards.items()},
        "faults": list(rs.faults),
        "faulty": list(rs.faulty),
        "rows": list(ROWS),
        "egos": list(egos),
        "sigmas": [float(s) for s in sigmas],
        "seed": seed,
    }
    return sha256_bytes(json.dumps(what, sort_keys=True).encode())


def _resume(path: Path, fresh: dict, log: list | None) -> dict:
    """The state in checkpoint ``path`` when it was written by this run (``fresh["key"]``), else ``fresh``."""
    if not path.exists():
        return fresh
    try:
        state = pickle.loads(path.read_bytes())  # the user's own file, written by this function's caller
    except Exception as exc:  # noqa: BLE001 - a truncated or foreign file: say which
        raise ValueError(f"checkpoint {path}: unreadable ({type(exc).__name__}); remove it to start again") from None
    if not isinstance(state, dict) or state.get("key") != fresh["key"]:
        raise ValueError(
            f"checkpoint {path}: written by another run (setting, faults or noise levels differ); "
            "remove it or give another --checkpoint"
        )
    if log is not None:  # the caller's list receives the decisions logged before the interruption
        log[:] = state["tally"].log or []
        state["tally"].log = log
    return state


def robust_setting(
    fits=None,
    agents: Sequence[str] = (),
    faults: Sequence[str] = (),
    faulty: Sequence[str] = (),
    guard_scenes: int = GUARD_SCENES,
    root=None,
    seed: int = 0,
    say: Callable[[str], None] | None = None,
) -> RobustSetting:
    """The setting of ``stamp eval robust``: the pairs in ``fits`` (default ``exports/fits/protocol``), the faults
    named (default: :data:`~.faults.DEFAULT`, the eight first built-ins; ``all``: every built-in) and each ego's
    guard, calibrated exactly as its pack's export calibrates it
    (:func:`~stamp_deploy.export.guard_profile.calibrate_group` on the group's clean traffic of the first
    ``guard_scenes`` validation scenes, as a pack exported with the group's fits is)."""
    say = say or (lambda msg: None)
    run = hetero_setting(fits=fits, agents=agents, root=root, seed=seed, say=say)
    setting = run.setting
    unknown = [f for f in faulty if f not in setting.agents]
    if unknown:
        raise ValueError(f"--faulty {unknown[0]!r} is not an agent of the setting ({', '.join(setting.agents)})")
    resolved = dict(resolve_fault(f) for f in fault_names(faults))
    pairs = next(iter(setting.pairs.values()))
    from ..zoo.registry import load_model

    protocol = load_model(next(iter(setting.pairs)))
    val = calibration_scenes(guard_scenes, root, seed)
    members = {name: (model, pairs[name]) for name, model in setting.agents.items()}
    say(f"guards: calibrating on the group's clean traffic of {len(val)} validation scenes")
    profiles = calibrate_group(members, val)
    guards = {name: Guard(profiles[name]) for name in setting.agents}
    return RobustSetting(setting, guards, resolved, list(faulty), protocol.eval())


def robust_markdown(result: dict, main_metrics: dict[str, str], title: str = "Faulty senders") -> str:
    """Per noise level and faulty type: one row per (fault, setting), one column per ego; then the guard's rates."""
    lines = [f"### {title}", ""]
    for sigma, block in ((k, v) for k, v in result.items() if k.startswith("sigma=")):
        for faulty, per_fault in block.items():
            egos = list(next(iter(per_fault.values()))["STAMP"])
            head = "no sender faulty" if faulty == CLEAN else f"faulty sender type: {faulty}"
            lines += [
                f"**{sigma.replace('sigma=', 'σ = ')}, {head}**",
                "",
                "| fault | setting | " + " | ".join(f"{e} ({main_metrics[e]})" for e in egos) + " |",
                "|---|---|" + "---:|" * len(egos),
            ]
            for label, rows in per_fault.items():
                for row in ROWS:
                    lines.append(
                        f"| {label} | {row} | "
                        + " | ".join(f"{rows[row][e][main_metrics[e]]:.3f}" for e in egos)
                        + " |"
                    )
            lines.append("")
    g = result["guard"]
    lines += [
        "**the guard's decisions** (refused / messages)",
        "",
        "| σ | fault | faulty messages refused | clean messages refused |",
        "|---|---|---:|---:|",
    ]
    for sigma, per_fault in g["decisions"].items():
        for label, kinds in per_fault.items():
            cell = lambda k, kinds=kinds: _cell(kinds[k]) if k in kinds else "—"  # noqa: E731
            lines.append(f"| {sigma.replace('sigma=', '')} | {label} | {cell('faulty')} | {cell('clean')} |")
    if g.get("families"):
        lines += [
            "",
            "**per corruption family** (detection: faulty messages refused; worst harm: STAMP + guard less the "
            "perfect defender, the most negative over the family's faults, faulty types and egos)",
            "",
            "| family | faults | σ | detection | worst harm | where |",
            "|---|---|---|---:|---:|---|",
        ]
        for family, f in g["families"].items():
            for sigma, c in f["sigmas"].items():
                rate = (
                    "—"
                    if c["detection_rate"] is None
                    else f"{c['refused']}/{c['faulty_messages']} ({c['detection_rate']:.1%})"
                )
                harm = "—" if c["worst_harm"] is None else f"{c['worst_harm']:+.3f}"
                lines.append(
                    f"| {family} | {', '.join(f['faults'])} | {sigma.replace('sigma=', '')} | {rate} | {harm} "
                    f"| {c['where'] or '—'} |"
                )
    t = g["time_per_message_ms"]
    lines += [
        "",
        f"The guard's tests took {t['guard']:.2f} ms per message, the reverter (torch) {t['reverter']:.2f} ms.",
        "",
    ]
    return "\n".join(lines)


def _cell(c: dict) -> str:
    why = ", ".join(f"{k} {v}" for k, v in sorted(c["by"].items()))
    return f"{c['refused']}/{c['messages']} ({c['rate']:.1%}{'; ' + why if why else ''})"


def robust_checks(
    result: dict,
    main_metrics: dict[str, str],
    below_alone: float = 0.01,
    clean_tolerance: float = 0.005,
    below_defender: float = 0.01,
) -> dict:
    """The issue's bars: with the guard, under every fault, every ego at least its non-collab metric less
    ``below_alone`` wherever STAMP is above non-collab on clean traffic (for that ego and noise level; the others
    are listed as skipped); without faults, STAMP + guard within ``clean_tolerance`` of STAMP; everywhere, STAMP +
    guard at least the perfect defender less ``below_defender``. Returns the worst cases."""
    worst_alone, worst_clean, worst_defender, skipped = None, None, None, []
    for sigma, block in ((k, v) for k, v in result.items() if k.startswith("sigma=")):
        clean = block[CLEAN][CLEAN]
        helps = {
            ego: clean["STAMP"][ego][main_metrics[ego]] > clean["non-collab"][ego][main_metrics[ego]]
            for ego in clean["STAMP"]
        }
        skipped += [f"{sigma} {ego}" for ego, yes in helps.items() if not yes]
        for faulty, per_fault in block.items():
            for label, rows in per_fault.items():
                for ego, m in rows["STAMP + guard"].items():
                    key = main_metrics[ego]
                    where = f"{sigma} {faulty} {label} {ego}"
                    gap = m[key] - rows["non-collab"][ego][key]
                    if helps.get(ego, True) and (worst_alone is None or gap < worst_alone["guard_minus_alone"]):
                        worst_alone = {"guard_minus_alone": gap, "where": where}
                    d = m[key] - rows["perfect defender"][ego][key]
                    if worst_defender is None or d < worst_defender["guard_minus_defender"]:
                        worst_defender = {"guard_minus_defender": d, "where": where}
                    if faulty == CLEAN:
                        d = abs(m[key] - rows["STAMP"][ego][key])
                        if worst_clean is None or d > worst_clean["abs_difference"]:
                            worst_clean = {"abs_difference": d, "where": f"{sigma} {ego}"}
    return {
        "guard_vs_alone": {
            **(worst_alone or {}),
            "skipped": skipped,  # (sigma, ego) where STAMP is not above non-collab on clean traffic
            "ok": worst_alone["guard_minus_alone"] >= -below_alone if worst_alone is not None else bool(skipped),
        },
        "guard_vs_defender": {
            **(worst_defender or {}),
            "ok": worst_defender is not None and worst_defender["guard_minus_defender"] >= -below_defender,
        },
        "guard_vs_stamp_clean": {
            **(worst_clean or {}),
            "ok": worst_clean is not None and worst_clean["abs_difference"] <= clean_tolerance,
        },
    }


def robust_figure(result: dict):
    """Per corruption family and noise level: the share of faulty messages the guard refused (bars, left axis) and
    its worst harm, STAMP + guard less the perfect defender (points, right axis, 0 at best): where the guard
    generalises and where it does not, at a glance."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    families = result["guard"]["families"]
    names = list(families)
    sigmas = sorted({s for f in families.values() for s in f["sigmas"]})
    x = np.arange(len(names))
    width = 0.8 / max(1, len(sigmas))
    fig, ax = plt.subplots(figsize=(1.1 * len(names) + 2.5, 4.0))
    harm = ax.twinx()
    for j, s in enumerate(sigmas):
        cells = [families[n]["sigmas"].get(s, {}) for n in names]
        offset = (j - (len(sigmas) - 1) / 2) * width
        label = s.replace("sigma=", "σ = ")
        ax.bar(x + offset, [c.get("detection_rate") or 0.0 for c in cells], width, label=f"refused, {label}", alpha=0.8)
        worst = [c.get("worst_harm") for c in cells]
        idx = [i for i, v in enumerate(worst) if v is not None]
        harm.plot(x[idx] + offset, [worst[i] for i in idx], "kv" if j else "k^", label=f"worst harm, {label}")
    ax.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("faulty messages refused")
    ax.set_ylim(0, 1.05)
    harm.set_ylabel("STAMP + guard less perfect defender (worst)")
    harm.axhline(-0.01, color="grey", lw=0.8, ls="--")
    low = min([-0.02] + [v for f in families.values() for c in f["sigmas"].values() if (v := c.get("worst_harm"))])
    harm.set_ylim(1.1 * low, 0.005)
    handles = [h for a in (ax, harm) for h in a.get_legend_handles_labels()[0]]
    fig.legend(handles=handles, loc="lower center", ncol=2 * len(sigmas), fontsize=7)
    ax.set_title("The guard per corruption family (none of them seen by its calibration)", fontsize=9)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    return fig
