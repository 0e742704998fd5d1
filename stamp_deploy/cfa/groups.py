"""Collaboration groups (the paper's appendix, made concrete).

A group is a protocol plus a membership rule. An agent may belong to several
groups and holds one adapter/reverter pair per group. A group may set
admission criteria on a candidate's fit validation measures (``fit.json``),
so that a weak agent cannot drag the group's strong members down (the
bottleneck effect the paper reports).

Groups file (JSON)::

    {"groups": [
        {"name": "lidar-core", "protocol": "protocol",
         "admission": {"min_protocol_metric": 0.6},
         "candidates": {"agent1-lidar-voxel-attn-det": "fits/agent1-lidar-voxel-attn-det", ...}},
        ...
    ]}

Candidate paths are relative to the groups file; a list of agent names
instead of a mapping means their default fit folders
(``exports/fits/<protocol>/<agent>``, where ``stamp fit-adapter`` writes). Admission criteria:
``min_protocol_metric`` (the protocol's main metric on the candidate's
adapted features), ``min_local_metric`` (the candidate's own metric on
reverted protocol features), ``max_feature_mse_adapt``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from .job import default_fit_dir
from .record import FIT_JSON, read_fit

__all__ = ["GroupRule", "GroupsFile", "admit", "load_groups", "CRITERIA"]

CRITERIA = ("min_protocol_metric", "min_local_metric", "max_feature_mse_adapt")


@dataclass(frozen=True)
class GroupRule:
    name: str
    protocol: str
    admission: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        unknown = [k for k in self.admission if k not in CRITERIA]
        if unknown:
            raise ValueError(f"group {self.name}: unknown admission criteria {unknown}; known: {', '.join(CRITERIA)}")
        for k, v in self.admission.items():
            if not isinstance(v, (int, float)) or isinstance(v, bool):
                raise ValueError(f"group {self.name}: admission {k} must be a number, got {v!r}")


def _metric(fit: dict, key: str) -> float:
    d = fit["validation"][key]
    return float(next(iter(d.values())))


def admit(rule: GroupRule, fit: dict, protocol_identity: dict) -> tuple[bool, list[str]]:
    """Decide from a fit.json whether a candidate joins the group; the reasons say why."""
    reasons = []
    ok = True
    want = (protocol_identity["id"], protocol_identity["version"])
    have = (fit["protocol"]["id"], fit["protocol"]["version"])
    if have != want:
        return False, [f"pair was fitted against protocol {have[0]} v{have[1]}, the group speaks {want[0]} v{want[1]}"]
    reasons.append(f"protocol {have[0]} v{have[1]}: matches")
    checks = {
        "min_protocol_metric": ("protocol_metric_on_adapted", ">="),
        "min_local_metric": ("local_metric_on_reverted", ">="),
        "max_feature_mse_adapt": ("feature_mse_adapt", "<="),
    }
    for crit, bound in rule.admission.items():
        measure, op = checks[crit]
        if measure == "feature_mse_adapt":
            value = float(fit["validation"][measure])
            label = "feature MSE of adapted features"
        else:
            value = _metric(fit, measure)
            label = f"{next(iter(fit['validation'][measure]))} on {'adapted' if 'adapted' in measure else 'reverted'} features"
        passed = value >= bound if op == ">=" else value <= bound
        ok &= passed
        reasons.append(f"{label} {value:.3f} {op} {bound}: {'pass' if passed else 'FAIL'}")
    if not rule.admission:
        reasons.append("no admission criteria: every candidate with a matching pair is admitted")
    return ok, reasons


@dataclass
class GroupsFile:
    path: Path
    rules: list[GroupRule]
    candidates: dict[str, dict[str, Path]]  # group -> agent -> fit dir


def load_groups(path: str | Path) -> GroupsFile:
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such groups file") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: malformed groups file ({exc})") from None
    groups = data.get("groups") if isinstance(data, dict) else None
    if not isinstance(groups, list) or not groups:
        raise ValueError(f'{path}: expected {{"groups": [...]}} with at least one group')
    rules, candidates = [], {}
    for k, g in enumerate(groups):
        where = f"{path}: groups[{k}]"
        if not isinstance(g, dict) or not {"name", "protocol", "candidates"} <= set(g):
            raise ValueError(f"{where}: needs name, protocol and candidates")
        if g["name"] in candidates:
            raise ValueError(f"{where}: duplicate group name {g['name']!r}")
        rules.append(GroupRule(g["name"], g["protocol"], dict(g.get("admission", {}))))
        cands = g["candidates"]
        if isinstance(cands, list) and all(isinstance(a, str) for a in cands):
            candidates[g["name"]] = {a: default_fit_dir(a, g["protocol"]) for a in cands}
        elif isinstance(cands, dict) and all(isinstance(d, str) for d in cands.values()):
            candidates[g["name"]] = {agent: (path.parent / d) for agent, d in cands.items()}
        else:
            raise ValueError(f"{where}: candidates must map agent -> fit folder, or list agent names")
    return GroupsFile(path, rules, candidates)


def resolve_members(groups_file: str | Path):
    """``(GroupsFile, {group: {agent: (admitted, reasons, fit dir)}})``: every candidate of every group judged
    against its group's admission rule from its ``fit.json``; a candidate with no fit yet is refused, the reason
    naming the command that fits it."""
    from ..zoo.registry import load_card

    gf = load_groups(groups_file)
    decisions = {}
    for rule in gf.rules:
        card = load_card(rule.protocol)
        if card.kind != "protocol":
            raise ValueError(f"{groups_file}: group {rule.name} names {rule.protocol!r}, which is not a zoo protocol")
        decisions[rule.name] = {}
        for agent, fit_dir in gf.candidates[rule.name].items():
            fit_json = fit_dir / FIT_JSON
            if not fit_json.exists():  # not fitted yet: a refusal that says how to become a candidate
                decisions[rule.name][agent] = (
                    False,
                    [
                        f"no pair fitted yet ({fit_json} does not exist): "
                        f"stamp fit-adapter {agent} --protocol {rule.protocol} --out {fit_dir}"
                    ],
                    fit_dir,
                )
                continue
            ok, reasons = admit(rule, read_fit(fit_json).to_dict(), card.protocol)
            decisions[rule.name][agent] = (ok, reasons, fit_dir)
    return gf, decisions
