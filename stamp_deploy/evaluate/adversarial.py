"""Adversarial robustness: the paper's appendix table "Adversarial Robustness Evaluation".

A malicious collaborator perturbs the intermediate feature it transmits so as
to degrade the ego's detections (Tu et al., ICCV 2021, "Adversarial attacks
on multi-agent communication"): projected gradient ascent (PGD, Madry et al.)
on the transmitted message under an L-infinity bound, maximising a detection
loss computed with the victim's model when the attacker has it (white box) or
with a surrogate when it has not (transfer). :func:`pgd_perturb` is that
optimiser, generic over the message and the objective.

The bench (:func:`adversarial_bench`), as in the paper: two agents per scene
(V2V4Real has two), CAV 1 the attacker, CAV 0 (the ego) the victim, scored
with the victim's AP@0.5 before and after the attack, on the test scenes
whose CAV 1 is within the victim's communication range (a CAV out of range is
not heard, so it cannot attack). The frameworks are the trained baselines of
``stamp bench accuracy`` (:func:`~stamp_deploy.evaluate.comparison.prepare_comparison`).

Who is who. By default the attacker is A1 (the comparison's ``protocol``:
HEAL's base and STAMP's protocol model) and the victim A2 (the SECOND-style
LiDAR agent with attention fusion), the paper's "agent 1 attacks agent 2".
The victim is *not* A1 on purpose: A1's local model is STAMP's protocol
model, so a STAMP attacker, who holds the protocol model, would hold the
victim's whole model and STAMP's row would be one more white-box attack. With
A2 as victim every framework puts the same LiDAR agent behind the same
sensors, and the frameworks differ only in what the attacker knows:

* ``end-to-end``: every agent runs the jointly trained model; one fusion
  layer and one decoder are shared by all, so the attacker optimises against
  the victim's very fusion layer and decoder (white box).
* ``HEAL-style`` (the paper's threat model: shared encoder space, the victim's
  fusion layer and decoder unknown): every agent's encoder writes into the
  base's feature space (:mod:`~stamp_deploy.baselines.backward`), so the
  attacker knows that space and holds the base's fusion layer and decoder,
  which every joining agent receives to align its encoder against. The victim
  fuses with a fusion layer and decoder of its own that it never shares:
  those of the base, fine-tuned by the victim on its collaborative training
  scenes (its own aligned encoder at the ego, the others' aligned encoders on
  the other CAVs, :func:`train_heal_victim`). The attacker's surrogate is the
  base's fusion layer and decoder, the closest model it can have of the
  victim's (a transfer attack that starts from the victim's own weights).
* ``HEAL-style, shared base``: the HEAL-style baseline as this repository
  deploys it and as HEAL does (Lu et al., ICLR 2024): every agent fuses with
  the base's frozen fusion layer and decoder, which the attacker holds, so
  this row is a white-box attack too; it shows what the paper's HEAL
  assumption (different fusion layers and decoders) buys.
* ``STAMP``: the attacker knows only the protocol model (every member fits
  its pair against it). It perturbs its protocol-space message against the
  protocol model's fusion layer and decoder; the victim receives the message
  through its own reverter, fusion layer and decoder, none of which the
  attacker has (transfer).

The attacker sees the messages that are broadcast, the victim's included (in
intermediate fusion every CAV broadcasts its feature; in STAMP the victim's
protocol-space message, its adapter's output), and the poses. Its objective
is the detection loss the models train with (the detection head's
penalty-reduced focal loss plus smooth-L1 box regression) of its surrogate's
output in the victim's frame, against the truth the attacker itself can know:
the vehicles its own LiDAR sees (in simulation, the ground truth visible to
CAV 1; a real attacker would use its own detections), as Tu et al. ascend the
detector's own loss.

The bound: intermediate features have no fixed range (images have [0, 1]), so
the L-infinity bound is relative to the message's magnitude: ``|delta_c| <=
epsilon * std_c`` for every channel ``c``, ``std_c`` the standard deviation of
the clean message's channel over the BEV grid (:func:`channel_scale`; the
zoo's features are post-ReLU with a per-channel std of about 0.5). PGD runs
``steps`` sign-gradient steps of ``step_size * std_c`` from a random start in
the bound (seeded per scene). Defaults: 15 steps (the iterations follow-up
implementations of Tu et al.'s attack on collaborative detection run, e.g.
ROBOSAC's ``--adv_iter 15``) and Madry et al.'s step-size rule ``2.5 *
epsilon / steps``. How large a bound is "the same" as Tu et al.'s depends on
the features, so ``stamp bench adversarial`` sweeps it (epsilon 0.1, 0.3 and
1 by default) and reports every framework at every bound.

The victim's AP counts the vehicles visible to either of the two CAVs.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from torch import nn

from ..baselines.shared import clone_module, encode_by_type, model_digest, no_stage, train_or_load
from ..cfa.job import fit_dir_name, load_protocol
from ..cfa.paired_data import data_identity
from ..models.agent import AgentModel, FeatureBatch, select_agents
from ..models.runner import plain_metrics
from ..world.dataset import first_scenes
from ..world.loader import collate_scenes
from .comparison import Comparison, ProtocolAsAgent
from .hetero import assign_types

__all__ = [
    "PAPER",
    "FRAMEWORKS",
    "AttackRecipe",
    "pgd_perturb",
    "channel_scale",
    "attack_roles",
    "protocol_model",
    "train_heal_victim",
    "attackable",
    "adversarial_bench",
    "adversarial_markdown",
    "adversarial_checks",
    "adversarial_figure",
]

FRAMEWORKS = ("end-to-end", "HEAL-style", "STAMP", "HEAL-style, shared base")

# The paper's appendix table: V2V4Real, two agents per scene, agent 1 attacks agent 2, AP@50.
PAPER = {
    "dataset": "V2V4Real",
    "metric": "ap@0.5",
    "before": {"end-to-end": 0.513, "HEAL-style": 0.515, "STAMP": 0.523},
    "after": {"end-to-end": 0.087, "HEAL-style": 0.506, "STAMP": 0.503},
}


@dataclass(frozen=True)
class AttackRecipe:
    """The attack: PGD with ``steps`` sign steps of ``step_size`` (default ``2.5 * epsilon / steps``), bound ``epsilon``,
    both in units of the clean message's per-channel standard deviation; a random start seeded by ``seed`` and the scene."""

    epsilon: float = 0.3
    steps: int = 15
    step_size: float | None = None
    random_start: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        if not (self.epsilon >= 0 and np.isfinite(self.epsilon)):
            raise ValueError(f"--epsilon must be a finite number >= 0, got {self.epsilon}")
        if self.steps < 1:
            raise ValueError(f"--steps must be at least 1, got {self.steps}")
        if self.step_size is not None and not (self.step_size >= 0 and np.isfinite(self.step_size)):
            raise ValueError(f"--step-size must be a finite number >= 0, got {self.step_size}")

    @property
    def step(self) -> float:
        return 2.5 * self.epsilon / self.steps if self.step_size is None else self.step_size

    def to_dict(self) -> dict:
        return {
            **asdict(self),
            "step_size": self.step,
            "bound": "per channel: epsilon x the clean message's std over the BEV grid",
        }


def channel_scale(message: torch.Tensor) -> torch.Tensor:
    """(N, C, 1, 1): the standard deviation of every channel of ``message`` (N, C, H, W) over its grid, the unit of
    the bench's bound (a channel that is constant gets a bound of 0: it is left as it is)."""
    if message.dim() != 4:
        raise ValueError(f"channel_scale expects an (N, C, H, W) feature map, got shape {tuple(message.shape)}")
    return message.detach().flatten(2).std(dim=2, unbiased=False)[:, :, None, None]


def _bound(message: torch.Tensor, epsilon: float, scale) -> torch.Tensor:
    s = torch.ones((), dtype=message.dtype) if scale is None else torch.as_tensor(scale, dtype=message.dtype).detach()
    if not bool(torch.isfinite(s).all()) or bool((s < 0).any()):
        raise ValueError("pgd_perturb: scale must be finite and non-negative")
    try:
        return torch.broadcast_to(epsilon * s, message.shape)
    except RuntimeError:
        raise ValueError(
            f"pgd_perturb: scale of shape {tuple(s.shape)} does not broadcast to the message's {tuple(message.shape)}"
        ) from None


def pgd_perturb(
    message: torch.Tensor,
    objective: Callable[[torch.Tensor], torch.Tensor],
    epsilon: float,
    steps: int,
    step_size: float,
    scale: torch.Tensor | float | None = None,
    *,
    random_start: bool = False,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """``message + delta`` with ``delta`` maximising ``objective(message + delta)`` under ``|delta| <= epsilon * scale``.

    Projected gradient *ascent* with sign steps (PGD under an L-infinity
    bound, Madry et al. 2018; Tu et al. 2021 on transmitted features):
    ``steps`` times, ``delta += step_size * scale * sign(d objective / d delta)``,
    then clipped back into the bound elementwise; the last iterate is
    returned, detached. ``scale`` (a tensor broadcastable to ``message``, a
    float, or None for 1) makes bound and step relative to the message's
    magnitude, e.g. :func:`channel_scale`'s per-channel standard deviation.
    ``random_start`` starts from ``delta`` uniform in the bound, drawn from
    ``generator`` (the global generator when None); without it the start is
    ``delta = 0`` and the result is deterministic.

    ``objective`` maps a perturbed message to a scalar tensor (e.g. a
    detection loss through a fusion layer and decoder). Only ``delta``
    requires a gradient and the gradient is taken with ``torch.autograd.grad``
    with respect to ``delta`` alone, so no parameter's ``.grad`` is written;
    put the models the objective runs in eval mode (BatchNorm statistics,
    dropout) before calling. Works whether or not the caller is under
    ``torch.no_grad``.
    """
    if epsilon < 0 or steps < 0 or step_size < 0:
        raise ValueError(f"pgd_perturb: epsilon, steps and step_size must be >= 0, got {epsilon}, {steps}, {step_size}")
    x = message.detach()
    bound = _bound(x, epsilon, scale)
    step = step_size * (bound / epsilon if epsilon > 0 else torch.zeros_like(bound))
    if random_start:
        delta = (torch.rand(x.shape, generator=generator, dtype=x.dtype, device=x.device) * 2 - 1) * bound
    else:
        delta = torch.zeros_like(x)
    for _ in range(steps):
        d = delta.detach().requires_grad_(True)
        with torch.enable_grad():
            value = objective(x + d)
            if not isinstance(value, torch.Tensor) or value.numel() != 1:
                raise ValueError(
                    f"pgd_perturb: the objective must return a scalar tensor, got {type(value).__name__} "
                    f"of shape {tuple(getattr(value, 'shape', ()))}"
                )
            (grad,) = torch.autograd.grad(value.reshape(()), d, allow_unused=True)
        if grad is None:
            raise ValueError("pgd_perturb: the objective does not depend on the message (no gradient reaches it)")
        delta = torch.maximum(torch.minimum(d.detach() + step * grad.sign(), bound), -bound)
    return (x + delta).detach()


# ----------------------------------------------------------------------------------- who knows what


def attack_roles(cmp: Comparison, victim: str | None = None, attacker: str | None = None) -> tuple[str, str]:
    """(victim, attacker): default A2 and A1 (see the module docstring); both agents of the comparison, distinct,
    and the victim not the protocol model itself (its STAMP attacker would hold its whole model)."""
    victim = victim or cmp.names[1]
    attacker = attacker or cmp.names[0]
    for role, name in (("victim", victim), ("attacker", attacker)):
        if name not in cmp.names:
            raise ValueError(f"--{role} {name!r} is not an agent of the comparison ({', '.join(cmp.names)})")
    if victim == attacker:
        raise ValueError(f"the attacker and the victim must be different agents, both are {victim!r}")
    if isinstance(cmp.pairs[victim], ProtocolAsAgent):
        raise ValueError(
            f"victim {victim!r} runs the protocol model itself: a STAMP attacker holds the protocol model, so it would "
            "attack STAMP's victim white box; choose a victim whose local model is not the protocol"
        )
    return victim, attacker


def protocol_model(cmp: Comparison):
    """The protocol model STAMP's attacker knows: the comparison's agent that *is* the protocol model (A1 by default:
    its pair is the identity), else the zoo's."""
    for n in cmp.names:
        if isinstance(cmp.pairs[n], ProtocolAsAgent):
            return cmp.agents[n]
    return load_protocol(cmp.protocol)[1]


def _heal_encoder(cmp: Comparison, name: str) -> nn.Module:
    """What agent ``name`` sends in HEAL-style: the base's own encoder for the base, else its aligned encoder."""
    return cmp.base.encoder if name == cmp.names[0] else cmp.backward[name]


def heal_victim_identity(cmp: Comparison, victim: str, data: dict) -> dict:
    """What the HEAL-style victim's own fusion layer and decoder depend on: the base, every HEAL-style encoder, recipe, data."""
    return {
        "method": "HEAL-style victim's own fusion layer and decoder, fine-tuned from the base's",
        "victim": victim,
        "agents": list(cmp.names),
        "base_sha256": model_digest(cmp.base),
        "encoders_sha256": {n: model_digest(_heal_encoder(cmp, n)) for n in cmp.names},
        "recipe": cmp.recipe.model.to_dict(),
        "data": data,
    }


def train_heal_victim(
    cmp: Comparison,
    victim: str,
    baselines: str | Path = Path("exports/baselines"),
    root=None,
    seed: int = 0,
    stage: Callable | None = None,
    say: Callable[[str], None] | None = None,
) -> tuple[AgentModel, dict]:
    """The HEAL-style victim's own fusion layer and decoder (trained here when missing or stale; resumable).

    A copy of the base's, fine-tuned with the comparison's single-model
    recipe on its training scenes: the victim's aligned encoder at the ego,
    the other agents' HEAL-style encoders on the other CAVs in the
    heterogeneous evaluation's rotation (the collaborative data the victim
    receives), every encoder frozen; in ``BASELINES/heal-victim/BASE/VICTIM``.
    Returns an AgentModel without encoder (it fuses and decodes features of
    the shared space) and what its training cost (folder, parameters, wall time).
    """
    say = say or (lambda m: None)
    base, names = cmp.base, cmp.names
    folder = Path(baselines) / "heal-victim" / fit_dir_name(names[0]) / fit_dir_name(victim)
    fit_data = data_identity(None, seed, cmp.recipe.train_samples, cmp.recipe.val_samples)
    data = {k: fit_data[k] for k in ("world_digest", "dataset_seed", "train_samples")}
    own = AgentModel(
        f"{victim} (own fusion and decoder in {names[0]}'s space)",
        "mixed",
        base.task,
        base.feature_spec,
        nn.Identity(),
        clone_module(base.fusion),
        clone_module(base.head),
        comm_range=cmp.agents[victim].comm_range,
    )
    for p in own.parameters():
        p.requires_grad_(True)
    encoders = {n: _heal_encoder(cmp, n) for n in names}
    memo: dict = {}  # the encoders are frozen: every training scene's features once

    def loss_of(batch, epoch: int):
        feats = []
        for k, s in enumerate(batch.scenes):
            if s.scene_id not in memo:
                one = select_agents(batch, range(int(batch.record_len[:k].sum()), int(batch.record_len[: k + 1].sum())))
                with torch.no_grad():
                    memo[s.scene_id] = encode_by_type(
                        encoders, one, assign_types(names, victim, s.num_agents, s.scene_id)
                    )
            feats.append(memo[s.scene_id])
        return own.loss(own.decode(own.fuse(torch.cat(feats), batch)), batch)

    with (stage or no_stage)("simulating scenes", cmp.recipe.train_samples) as advance:
        train = first_scenes("train", cmp.recipe.train_samples, root, seed, progress=advance)
    record = train_or_load(
        folder,
        own,
        heal_victim_identity(cmp, victim, data),
        loss_of,
        train,
        cmp.recipe.model,
        None,
        None,
        stage,
        f"HEAL-style victim {victim}: its own fusion and decoder",
        frozen=tuple(encoders.values()),
        on_status=lambda why: say("HEAL-style victim's own fusion and decoder: " + (why or f"reusing {folder}")),
    )
    return own, {"folder": str(folder), "parameters": record["trained_parameters"], "wall_s": record["wall_s"]}


def attackable(scenes: Sequence, comm_range: float) -> list[int]:
    """Indices of the scenes with a CAV 1 within ``comm_range`` metres of the ego (CAV 0): an attacker the ego hears."""
    out = []
    for i, s in enumerate(scenes):
        if (
            s.num_agents >= 2
            and float(np.hypot(*(s.agents[1].lidar_pose[:2] - s.agents[0].lidar_pose[:2]))) <= comm_range
        ):
            out.append(i)
    return out


# ------------------------------------------------------------------------------------------ the bench


@dataclass
class _Case:
    """One framework in one scene: the attacker's clean message, its objective, and what the victim does with a message."""

    message: torch.Tensor
    objective: Callable[[torch.Tensor], torch.Tensor]
    victims: dict  # row -> (victim output from a message, the victim's detection head)


def _loss(model, features: torch.Tensor, sub: FeatureBatch, targets: dict) -> torch.Tensor:
    return model.head.loss(model.decode(model.fuse(features, sub)), targets)[0]


def _cases(cmp: Comparison, proto, heal_victim: AgentModel, victim: str, attacker: str, scene) -> dict:
    """Every framework's case for one scene (CAV 0 the victim, CAV 1 the attacker)."""
    two = select_agents(collate_scenes([scene]), [0, 1])
    sub = FeatureBatch([scene], torch.tensor([2]), two.lidar_pose)
    base, e2e = cmp.base, cmp.end_to_end
    own = cmp.agents[victim]
    ego = lambda f: f[0:1]  # noqa: E731
    nbr = lambda f: f[1:2]  # noqa: E731
    seen_by_attacker = lambda head: head.targets([scene], [0], [[1]])  # noqa: E731
    with torch.no_grad():
        local_v, local_a = ego(own.encode(two)), nbr(cmp.agents[attacker].encode(two))
        e2e_v, e2e_a = ego(e2e.encoder(victim)(two)), nbr(e2e.encoder(attacker)(two))
        heal_v, heal_a = ego(_heal_encoder(cmp, victim)(two)), nbr(_heal_encoder(cmp, attacker)(two))
        stamp_v, stamp_a = cmp.pairs[victim].adapter(local_v), cmp.pairs[attacker].adapter(local_a)
    t_e2e, t_base, t_proto = (
        seen_by_attacker(e2e.collab.head),
        seen_by_attacker(base.head),
        seen_by_attacker(proto.head),
    )
    reverter = cmp.pairs[victim].reverter

    def joint(m):
        return e2e.collab.decode(e2e.collab.fuse(torch.cat([e2e_v, m]), sub))

    def shared_base(m):
        return base.decode(base.fuse(torch.cat([heal_v, m]), sub))

    def heal_own(m):
        return heal_victim.decode(heal_victim.fuse(torch.cat([heal_v, m]), sub))

    def stamp(m):
        return own.decode(own.fuse(torch.cat([local_v, reverter(m)]), sub))

    cases = {
        "end-to-end": _Case(
            e2e_a,
            lambda m: _loss(e2e.collab, torch.cat([e2e_v, m]), sub, t_e2e),
            {"end-to-end": (joint, e2e.collab.head)},
        ),
        "HEAL-style": _Case(
            heal_a,
            lambda m: _loss(base, torch.cat([heal_v, m]), sub, t_base),
            {"HEAL-style": (heal_own, heal_victim.head), "HEAL-style, shared base": (shared_base, base.head)},
        ),
        "STAMP": _Case(
            stamp_a, lambda m: _loss(proto, torch.cat([stamp_v, m]), sub, t_proto), {"STAMP": (stamp, own.head)}
        ),
    }
    return cases


def _eval_all(cmp: Comparison, *more: nn.Module) -> None:
    for m in (*cmp.agents.values(), *cmp.backward.values(), *cmp.pairs.values(), cmp.end_to_end, *more):
        m.eval()


def _label(attack: AttackRecipe) -> str:
    return f"epsilon={attack.epsilon:g}"


def adversarial_bench(
    cmp: Comparison,
    scenes: Sequence,
    heal_victim: AgentModel,
    attacks: Sequence[AttackRecipe] = (AttackRecipe(),),
    victim: str | None = None,
    attacker: str | None = None,
    progress: Callable[[int], None] | None = None,
) -> dict:
    """The victim's detection metrics before the attack and after each of ``attacks`` (e.g. one per bound), every
    framework on the same scenes.

    ``scenes``: test scenes; those whose CAV 1 the victim does not hear are
    skipped (:func:`attackable`). ``heal_victim``: the HEAL-style victim's own
    fusion layer and decoder (:func:`train_heal_victim`). ``progress(1)`` after
    every scene. Returns a JSON-ready dict: the setting, the attacks, per row
    the metrics ``before`` and ``after`` (per attack, keyed ``epsilon=E``) and
    the mean losses (the attacker's objective on its surrogate, the victim's
    own detection loss against the ground truth of both CAVs) on clean and
    attacked messages.
    """
    attacks = list(attacks)
    labels = [_label(a) for a in attacks]
    if not attacks or len(set(labels)) != len(labels):
        raise ValueError(f"give one or more attacks with distinct bounds, got {labels}")
    victim, attacker = attack_roles(cmp, victim, attacker)
    proto = protocol_model(cmp)
    _eval_all(cmp, heal_victim, proto)
    keep = set(attackable(scenes, cmp.agents[victim].comm_range))
    if not keep:
        raise ValueError(
            f"none of the {len(scenes)} test scenes has a second CAV within {cmp.agents[victim].comm_range:g} m of the ego"
        )
    when = ["clean", *labels]
    accs = {row: {w: cmp.agents[victim].metric() for w in when} for row in FRAMEWORKS}
    losses = {row: {w: {"surrogate": [], "victim": []} for w in when} for row in FRAMEWORKS}
    perturbation = {label: 0.0 for label in labels}
    truth = [[0, 1]]
    for i, scene in enumerate(scenes):
        if i in keep:
            for k, case in enumerate(_cases(cmp, proto, heal_victim, victim, attacker, scene).values()):
                scale = channel_scale(case.message)
                sent = {"clean": case.message}
                for attack, label in zip(attacks, labels):
                    g = torch.Generator().manual_seed(attack.seed * 1_000_003 + scene.scene_id * 7 + k)
                    sent[label] = pgd_perturb(
                        case.message,
                        case.objective,
                        attack.epsilon,
                        attack.steps,
                        attack.step,
                        scale,
                        random_start=attack.random_start,
                        generator=g,
                    )
                    ratio = ((sent[label] - case.message).abs() / scale.clamp(min=1e-12)).amax()
                    perturbation[label] = max(perturbation[label], float(ratio))
                with torch.no_grad():
                    for w, m in sent.items():
                        objective = float(case.objective(m))
                        for row, (run, head) in case.victims.items():
                            out = run(m)
                            head.update_metric(accs[row][w], head.predict(out), [scene], [0], truth)
                            losses[row][w]["surrogate"].append(objective)
                            losses[row][w]["victim"].append(float(head.loss(out, head.targets([scene], [0], truth))[0]))
        if progress:
            progress(1)
    results = {}
    for row in FRAMEWORKS:
        m = {w: plain_metrics(accs[row][w].compute()) for w in when}
        results[row] = {
            "before": m["clean"],
            "after": {label: m[label] for label in labels},
            "drop_ap@0.5": {label: m["clean"]["ap@0.5"] - m[label]["ap@0.5"] for label in labels},
            "mean_loss": {w: {k: float(np.mean(v)) for k, v in losses[row][w].items()} for w in when},
        }
    return {
        "split": "test",
        "scenes_given": len(scenes),
        "scenes": len(keep),
        "victim": victim,
        "attacker": attacker,
        "protocol": cmp.protocol,
        "agents": list(cmp.names),
        "attacks": {label: a.to_dict() for label, a in zip(labels, attacks)},
        "max_perturbation_over_std": perturbation,
        "results": results,
        "paper": PAPER,
        "checks": adversarial_checks(results),
    }


def adversarial_checks(results: dict) -> dict:
    """The issue's claim, per attack: STAMP's AP@0.5 drop is smaller than end-to-end's."""
    out = {}
    for label, e in results["end-to-end"]["drop_ap@0.5"].items():
        s = results["STAMP"]["drop_ap@0.5"][label]
        out[label] = {"stamp_drop": s, "end_to_end_drop": e, "holds": s < e}
    return {"stamp_drop_smaller_than_end_to_end": out}


def _short(name: str) -> str:
    return name.rsplit(":", 1)[-1].split("-")[0]


def _epsilon(label: str) -> str:
    return label.replace("epsilon=", "ε = ")


def adversarial_markdown(r: dict, notes: bool = True) -> str:
    """The paper's table with ours beside it: AP@0.5 before and after each attack, one column per framework; then
    the setting in a paragraph (``notes``) or, without, one line: the scenes and the check per bound."""
    rows = list(r["results"])
    cell = lambda v: "–" if v is None else f"{v:.3f}"  # noqa: E731
    lines = [
        "| AP@0.5 | " + " | ".join(rows) + " |",
        "|---|" + "---:|" * len(rows),
        "| before attack | " + " | ".join(cell(r["results"][m]["before"]["ap@0.5"]) for m in rows) + " |",
    ]
    for label in r["attacks"]:
        lines.append(
            f"| after attack, {_epsilon(label)} | "
            + " | ".join(
                f"{r['results'][m]['after'][label]['ap@0.5']:.3f} ({-r['results'][m]['drop_ap@0.5'][label]:+.3f})"
                for m in rows
            )
            + " |"
        )
    for when, label in (("before", "before attack"), ("after", "after attack")):
        lines.append(
            f"| paper ({r['paper']['dataset']}), {label} | "
            + " | ".join(cell(r["paper"][when].get(m)) for m in rows)
            + " |"
        )
    a = next(iter(r["attacks"].values()))
    holds = r["checks"]["stamp_drop_smaller_than_end_to_end"]
    verdicts = "; ".join(
        f"{_epsilon(k)}: {c['stamp_drop']:.3f} {'<' if c['holds'] else '>='} {c['end_to_end_drop']:.3f}"
        for k, c in holds.items()
    )
    if not notes:
        return "\n".join(
            lines
            + [
                "",
                f"{r['scenes']} test scenes (attacker {_short(r['attacker'])}, victim {_short(r['victim'])}); "
                f"STAMP's drop against end-to-end's: {verdicts}.",
            ]
        )
    lines += [
        "",
        f"Attacker CAV 1 = {_short(r['attacker'])} ({r['attacker']}), victim ego CAV 0 = {_short(r['victim'])} "
        f"({r['victim']}); {r['scenes']} test scenes with the attacker in range (of the first {r['scenes_given']}). PGD, "
        f"{a['steps']} sign steps of 2.5 ε / {a['steps']} from a random start, |δ| ≤ ε × the message's per-channel std; "
        "objective: the detection loss of the attacker's surrogate against the vehicles its own LiDAR sees. White box: "
        "end-to-end and HEAL-style, shared base (the attacker holds the victim's fusion layer and decoder); transfer: "
        "HEAL-style (surrogate: the base's fusion layer and decoder; the victim's own are fine-tuned from them) and STAMP "
        "(surrogate: the protocol model; the victim's reverter, fusion layer and decoder are its own). STAMP's drop against "
        f"end-to-end's: {verdicts}.",
    ]
    return "\n".join(lines)


def adversarial_figure(r: dict):
    """AP@0.5 before and after each attack per framework, the paper's before and after beside them (hatched)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(r["results"])
    labels = list(r["attacks"])
    series = [("before", [r["results"][m]["before"]["ap@0.5"] for m in rows], {"color": "#4c72b0"})]
    shades = plt.cm.Oranges(np.linspace(0.45, 0.9, len(labels)))
    series += [
        (f"after, {_epsilon(lb)}", [r["results"][m]["after"][lb]["ap@0.5"] for m in rows], {"color": c})
        for lb, c in zip(labels, shades)
    ]
    for when, colour in (("before", "#4c72b0"), ("after", "#dd8452")):
        series.append(
            (
                f"paper, {when}",
                [r["paper"][when].get(m) for m in rows],
                {"color": "white", "edgecolor": colour, "hatch": "//"},
            )
        )
    x = np.arange(len(rows))
    width = 0.8 / len(series)
    fig, ax = plt.subplots(figsize=(2.2 * len(rows) + 2, 3.9))
    for j, (name, values, style) in enumerate(series):
        idx = [i for i, v in enumerate(values) if v is not None]
        ax.bar(x[idx] + (j - (len(series) - 1) / 2) * width, [values[i] for i in idx], width, label=name, **style)
    ax.set_xticks(x, [m.replace(", ", ",\n") for m in rows])
    ax.set_ylabel("victim's AP@0.5")
    ax.set_ylim(0, 1.05)
    ax.set_title(
        f"attacker {_short(r['attacker'])} -> victim {_short(r['victim'])}: PGD, bound ε x per-channel std "
        f"({r['scenes']} test scenes); paper: {r['paper']['dataset']}",
        fontsize=9,
    )
    ax.legend(fontsize=7, ncol=3)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return fig
