"""The paper's Table 2 in one harness: late fusion, end-to-end, HEAL-style and STAMP side by side.

Protocol of the table (columns ``A1``, ``+A2``, ..., ``+AN``):

* the ego of every test scene always runs A1's model (HEAL's base, and here
  STAMP's protocol model too); it is scored with A1's detection metric
  (AP at IoU 0.3 / 0.5 / 0.7, ground truth visible to any CAV of the scene);
* column ``A1``: every CAV runs A1 (homogeneous collaboration);
* column ``+Ak``: the other CAVs run A2..Ak, rotating with the scene
  (:func:`~stamp_deploy.evaluate.hetero.assign_types`, the heterogeneous
  evaluation's own rotation), so every added agent shows up as a neighbour;
* pose noise sigma (m on x, y; deg on yaw) perturbs the poses used to move
  features or boxes, drawn per scene and CAV exactly as in ``stamp eval
  hetero`` (:func:`~stamp_deploy.models.runner.noisy_poses`); every method
  sees the same noisy poses.

Per method, what a neighbour of type t sends and the ego does with it:

* late fusion: t's full model alone -> boxes -> moved to the ego frame, cropped to its extent -> NMS with the ego's boxes;
* end-to-end: t's jointly trained encoder -> the shared fusion + decoder;
* HEAL-style: t's encoder aligned to A1's frozen fusion + decoder;
* STAMP: t's frozen local encoder -> t's adapter -> (A1 is the protocol model: its reverter is the identity) -> A1's fusion + decoder.

:func:`prepare_comparison` trains what is missing (STAMP pairs through
``stamp fit-adapter``'s job, HEAL encoders, the end-to-end model; all
resumable, all on the same training scenes) and :func:`evaluate_comparison`
scores everything in one pass over the test scenes.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import torch
from torch import nn

from ..baselines.backward import train_backward
from ..baselines.end_to_end import end_to_end_recipe, train_end_to_end
from ..baselines.late import late_fusion, single_agent_predictions
from ..baselines.shared import model_digest, no_stage
from ..cfa.fit import FitRecipe
from ..cfa.job import fit_adapter, fit_dir_name, fit_status, load_pair, load_protocol
from ..cfa.paired_data import data_identity
from ..cfa.record import FIT_JSON, read_fit
from ..geometry.pose import PoseNoise
from ..models.agent import FeatureBatch
from ..models.runner import noisy_poses, plain_metrics
from ..models.train import TrainRecipe
from ..world.dataset import first_scenes
from ..world.loader import collate_scenes
from ..zoo.resolve import resolve_agent
from ..zoo.trainer import ZOO_RECIPE
from .hetero import HeteroSetting, assemble, assign_types

__all__ = [
    "METHODS",
    "ComparisonRecipe",
    "Comparison",
    "column_labels",
    "column_types",
    "prepare_comparison",
    "evaluate_comparison",
    "comparison_markdown",
    "comparison_checks",
    "comparison_figure",
]

METHODS = ("late fusion", "end-to-end", "HEAL-style", "STAMP")


@dataclass(frozen=True)
class ComparisonRecipe:
    """How every trained part of the comparison is trained, on the same first ``train_samples`` training scenes.

    ``epochs`` is the per-model unit (the paper's 30; 10 by default, the zoo
    recipe's own epochs, i.e. the paper's scaled by 1/3): each HEAL encoder gets
    ``epochs``, the end-to-end model ``epochs * N`` (the paper's 30 N, scaled
    by the same 1/3); the STAMP pairs get ``fit`` (the paper's full 5 epochs
    by default, not scaled), validated on ``val_samples``. Learning rate,
    schedule shape (drop at 70 %), batch size and seed are the zoo's.
    """

    train_samples: int = 100
    val_samples: int = 50
    epochs: int = 10
    fit: FitRecipe = field(default_factory=FitRecipe)

    def __post_init__(self) -> None:
        if self.train_samples < 1 or self.val_samples < 1 or self.epochs < 1:
            raise ValueError(f"invalid comparison recipe: {self}")

    @property
    def model(self) -> TrainRecipe:
        """The single-model recipe (one HEAL encoder)."""
        return replace(
            ZOO_RECIPE, epochs=self.epochs, lr_step=max(1, round(self.epochs * ZOO_RECIPE.lr_step / ZOO_RECIPE.epochs))
        )

    def to_dict(self) -> dict:
        return {
            "train_samples": self.train_samples,
            "val_samples": self.val_samples,
            "epochs": self.epochs,
            "model": self.model.to_dict(),
            "fit": self.fit.to_dict(),
        }


class ProtocolAsAgent(nn.Module):
    """The pair of an agent whose local model *is* the protocol model: nothing to translate."""

    def __init__(self) -> None:
        super().__init__()
        self.adapter, self.reverter = nn.Identity(), nn.Identity()


@dataclass
class Comparison:
    """Everything the table needs: the agents, STAMP's pairs, HEAL's encoders and the end-to-end model."""

    names: list[str]
    agents: dict
    protocol: str
    pairs: dict
    backward: dict
    end_to_end: object
    training: dict  # method -> what its training cost (records of fit.json / train.json)
    recipe: ComparisonRecipe

    @property
    def base(self):
        return self.agents[self.names[0]]

    @property
    def stamp_setting(self) -> HeteroSetting:
        return HeteroSetting(self.agents, {self.protocol: self.pairs})


def column_labels(n: int) -> list[str]:
    return ["A1"] + [f"+A{k}" for k in range(2, n + 1)]


def column_types(names: Sequence[str], k: int, num_agents: int, scene_index: int) -> list[str]:
    """Model of every CAV in column ``k`` (1-based): all A1 for ``k = 1``, else ego A1 and A2..Ak in rotation."""
    if k == 1:
        return [names[0]] * num_agents
    return assign_types(list(names[:k]), names[0], num_agents, scene_index)


def _pair_status(folder: Path, agent, card, recipe: FitRecipe, data: dict) -> str | None:
    """:func:`~stamp_deploy.cfa.job.fit_status`, except that a recipe key a fit.json lacks counts as its default
    (the fit predates that option, whose default is what it did), so older valid pairs are not refitted."""
    why = fit_status(folder, agent, card, recipe, data)
    if why != "fitted with another recipe: refitting":
        return why
    stored = read_fit(folder / FIT_JSON).recipe
    wanted = json.loads(json.dumps(recipe.to_dict()))
    defaults = json.loads(json.dumps(FitRecipe().to_dict()))
    return None if {**defaults, **stored} == wanted else why


def _detection_agents(names: list[str]) -> dict:
    """The agents ``names`` (at least two, distinct, A1 first), each a detection model."""
    if len(names) < 2 or len(set(names)) != len(names):
        raise ValueError(f"the comparison needs at least two distinct agents (A1 first), got {names}")
    agents = {n: resolve_agent(n) for n in names}
    for n, m in agents.items():
        if getattr(m, "task", None) != "detection":
            raise ValueError(
                f"{n}: the comparison is detection-only (late fusion merges boxes); its task is {getattr(m, 'task', None)!r}"
            )
    return agents


def _stamp_pairs(
    names: list[str],
    agents: dict,
    protocol: str,
    card,
    proto_digest: str,
    recipe: ComparisonRecipe,
    fits: Path,
    fit_data: dict,
    root,
    seed: int,
    cache_root,
    stage: Callable,
    say: Callable[[str], None],
) -> tuple[dict, dict]:
    """STAMP: one pair per agent against the protocol (none for the protocol model itself, whose digest is
    ``proto_digest``), fitted when missing or stale; returns (pairs, their training costs)."""
    pairs, training = {}, {}
    for n in names:
        if model_digest(agents[n]) == proto_digest:
            pairs[n] = ProtocolAsAgent()
            training[n] = {"pair": "none: the agent's model is the protocol model", "wall_s": 0.0}
            continue
        d = fits / fit_dir_name(n)
        why = _pair_status(d, agents[n], card, recipe.fit, fit_data)
        if why is not None:
            say(f"STAMP pair {n} -> {protocol}: {why}")
            fit_adapter(
                n,
                protocol,
                d,
                recipe.fit,
                train_samples=recipe.train_samples,
                val_samples=recipe.val_samples,
                root=root,
                seed=seed,
                cache_root=cache_root,
                stage=stage,
            )
        else:
            say(f"STAMP pair {n} -> {protocol}: reusing {d}")
        pairs[n], fit = load_pair(d, agents[n], card)
        w = fit["wall_s"]
        training[n] = {
            "folder": str(d),
            "parameters": fit["num_parameters"]["total"],
            "fit_s": w["fit"],
            "feature_cache_s": w["feature_cache_build"].get("local_train", 0.0),
            "wall_s": round(w["fit"] + w["feature_cache_build"].get("local_train", 0.0), 2),
        }
    return pairs, training


def _heal_encoders(
    names: list[str],
    agents: dict,
    train,
    single: TrainRecipe,
    baselines: Path,
    data_id: dict,
    stage: Callable,
    say: Callable[[str], None],
) -> tuple[dict, dict]:
    """HEAL-style: every agent after A1 aligned to A1's frozen model; returns (encoders, their training costs)."""
    base = agents[names[0]]
    backward, training = {}, {}
    for n in names[1:]:
        folder = baselines / "backward" / fit_dir_name(names[0]) / fit_dir_name(n)
        backward[n], rec = train_backward(
            base,
            agents[n],
            n,
            train,
            single,
            folder,
            data_id,
            stage=stage,
            description=f"HEAL-style: align {n} to {names[0]}",
            on_status=lambda why, n=n, folder=folder: say(f"HEAL-style encoder {n}: " + (why or f"reusing {folder}")),
        )
        training[n] = {"folder": str(folder), "parameters": rec["trained_parameters"], "wall_s": rec["wall_s"]}
    return backward, training


def _end_to_end_model(
    names: list[str],
    agents: dict,
    train,
    single: TrainRecipe,
    baselines: Path,
    data_id: dict,
    stage: Callable,
    say: Callable[[str], None],
) -> tuple:
    """End-to-end: all agents' encoders, fusion and decoder trained together; returns (model, its training cost)."""
    joint = end_to_end_recipe(single, len(names))
    key = hashlib.sha256(json.dumps(names).encode()).hexdigest()[:8]
    folder = baselines / "end-to-end" / f"{len(names)}-agents-{key}"
    e2e, rec = train_end_to_end(
        names,
        agents,
        train,
        joint,
        folder,
        data_id,
        stage=stage,
        description=f"end-to-end: {len(names)} agents, {joint.epochs} epochs",
        on_status=lambda why: say("end-to-end model: " + (why or f"reusing {folder}")),
    )
    return e2e, {
        "folder": str(folder),
        "parameters": rec["trained_parameters"],
        "epochs": joint.epochs,
        "wall_s": rec["wall_s"],
    }


def prepare_comparison(
    names: Sequence[str],
    protocol: str = "protocol",
    recipe: ComparisonRecipe = ComparisonRecipe(),
    fits: str | Path = Path("exports/fits/protocol"),
    baselines: str | Path = Path("exports/baselines"),
    root=None,
    seed: int = 0,
    cache_root=None,
    stage: Callable | None = None,
    say: Callable[[str], None] | None = None,
) -> Comparison:
    """Load the agents and train (or load) every method's trained parts.

    ``stage(description, total)`` is the progress-bar factory of
    :func:`~stamp_deploy.cfa.job.fit_adapter`; ``say`` hears what is reused and what is trained.
    """
    stage = stage or no_stage
    say = say or (lambda m: None)
    names = list(names)
    agents = _detection_agents(names)
    card, proto_model = load_protocol(protocol)
    proto_digest = model_digest(proto_model)
    fits, baselines = Path(fits), Path(baselines)
    training = {}
    fit_data = data_identity(None, seed, recipe.train_samples, recipe.val_samples)
    pairs, training["STAMP"] = _stamp_pairs(
        names, agents, protocol, card, proto_digest, recipe, fits, fit_data, root, seed, cache_root, stage, say
    )

    # the same training scenes for HEAL and end-to-end as for the pairs
    with stage("simulating scenes", recipe.train_samples) as advance:
        train = first_scenes("train", recipe.train_samples, root, seed, progress=advance)
    data_id = {k: fit_data[k] for k in ("world_digest", "dataset_seed", "train_samples")}
    backward, training["HEAL-style"] = _heal_encoders(
        names, agents, train, recipe.model, baselines, data_id, stage, say
    )
    e2e, training["end-to-end"] = _end_to_end_model(names, agents, train, recipe.model, baselines, data_id, stage, say)
    training["late fusion"] = {"wall_s": 0.0, "parameters": 0}
    return Comparison(names, agents, protocol, pairs, backward, e2e, training, recipe)


def _stack(feats: dict, types: list[str]) -> torch.Tensor:
    return torch.cat([feats[t][k : k + 1] for k, t in enumerate(types)])


@torch.no_grad()
def evaluate_comparison(
    cmp: Comparison,
    scenes: Sequence,
    sigmas: Sequence[float] = (0.0, 0.2, 0.4),
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
) -> dict:
    """``{sigma: {method: {column: metrics}}}`` on ``scenes``, every method in the same pass."""
    names, base, e2e = cmp.names, cmp.base, cmp.end_to_end
    for m in (*cmp.agents.values(), *cmp.backward.values(), *cmp.pairs.values(), e2e):
        m.eval()
    setting = cmp.stamp_setting
    cols = column_labels(len(names))
    accs = {s: {m: {c: base.metric() for c in cols} for m in METHODS} for s in sigmas}
    head = base.head
    for si in range(len(scenes)):
        scene = scenes[si]
        batch = collate_scenes([scene])
        local = {n: cmp.agents[n].encode(batch) for n in names}  # every model on every CAV's sensors
        aligned = {names[0]: local[names[0]], **{n: cmp.backward[n](batch) for n in names[1:]}}
        joint = {n: e2e.encoder(n)(batch) for n in names}
        alone = {n: single_agent_predictions(cmp.agents[n], local[n]) for n in names}
        poses = {s: noisy_poses(batch, PoseNoise(s, seed=seed)) for s in sigmas}
        memo: dict = {}
        for k, col in enumerate(cols, start=1):
            types = column_types(names, k, scene.num_agents, si)
            x_stamp, keep = assemble(setting, local, names[0], types, "STAMP", memo)
            sub = FeatureBatch.of_agents(batch, keep)
            x_heal, x_e2e = _stack(aligned, types), _stack(joint, types)
            for s in sigmas:
                p = poses[s]
                outs = {
                    "STAMP": base.predict(base.decode(base.fuse(x_stamp, sub, p[keep]))),
                    "HEAL-style": base.predict(base.decode(base.fuse(x_heal, batch, p))),
                    "end-to-end": e2e.collab.predict(e2e.collab.decode(e2e.collab.fuse(x_e2e, batch, p))),
                    "late fusion": [
                        late_fusion(
                            [alone[t][j] for j, t in enumerate(types)],
                            p,
                            head.nms_iou,
                            extent=base.feature_spec,
                            comm_range=base.comm_range,
                            max_out=head.max_detections,
                        )
                    ],
                }
                for method, pred in outs.items():
                    base.update_metric(accs[s][method][col], pred, batch)
        if progress:
            progress(1)
    return {
        f"sigma={s}": {m: {c: plain_metrics(accs[s][m][c].compute()) for c in cols} for m in METHODS} for s in sigmas
    }


def comparison_markdown(
    result: dict, thresholds: Sequence[str] = ("ap@0.3", "ap@0.5"), title: str = "Heterogeneous detection"
) -> str:
    """One block per noise level; rows are methods, columns A1..+AN for each AP threshold (the paper's Table 2)."""
    lines = [f"### {title}", ""]
    for sigma, block in result.items():
        cols = list(next(iter(block.values())))
        lines.append(f"**pose noise {sigma.replace('sigma=', 'σ = ')}**")
        lines.append("")
        lines.append("| method | " + " | ".join(f"{t.upper()} {c}" for t in thresholds for c in cols) + " |")
        lines.append("|---|" + "---:|" * (len(thresholds) * len(cols)))
        best = {(t, c): max(b[c][t] for b in block.values()) for t in thresholds for c in cols}
        for method, per_col in block.items():
            cells = [
                f"**{per_col[c][t]:.3f}**" if per_col[c][t] == best[(t, c)] else f"{per_col[c][t]:.3f}"
                for t in thresholds
                for c in cols
            ]
            lines.append(f"| {method} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def comparison_checks(result: dict, tolerance: float = 0.02) -> dict:
    """The issue's claims on the table: STAMP with all agents within ``tolerance`` AP@0.5 of the better of
    end-to-end and HEAL-style at sigma 0, and above late fusion at the largest noise level."""
    out = {}
    s0 = result.get("sigma=0.0")
    if s0 is not None:
        last = list(s0["STAMP"])[-1]
        best = max(s0["end-to-end"][last]["ap@0.5"], s0["HEAL-style"][last]["ap@0.5"])
        gap = s0["STAMP"][last]["ap@0.5"] - best
        out["stamp_vs_best_intermediate_sigma0"] = {
            "column": last,
            "stamp": s0["STAMP"][last]["ap@0.5"],
            "best_of_e2e_heal": best,
            "difference": gap,
            "holds": gap >= -tolerance,
            "tolerance": tolerance,
        }
    noisy = max(result, key=lambda k: float(k.split("=")[1]))
    if noisy != "sigma=0.0":
        b = result[noisy]
        last = list(b["STAMP"])[-1]
        out[f"stamp_vs_late_fusion_{noisy.replace('=', '')}"] = {
            "column": last,
            "stamp": b["STAMP"][last]["ap@0.5"],
            "late_fusion": b["late fusion"][last]["ap@0.5"],
            "difference": b["STAMP"][last]["ap@0.5"] - b["late fusion"][last]["ap@0.5"],
            "holds": b["STAMP"][last]["ap@0.5"] > b["late fusion"][last]["ap@0.5"],
        }
    return out


def comparison_figure(result: dict, threshold: str = "ap@0.5"):
    """AP against the number of agent types, one panel per noise level, one line per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(result), figsize=(4.2 * len(result), 3.6), squeeze=False, sharey=True)
    for ax, (sigma, block) in zip(axes[0], result.items()):
        for method, per_col in block.items():
            cols = list(per_col)
            ax.plot(range(len(cols)), [per_col[c][threshold] for c in cols], marker="o", label=method)
        ax.set_xticks(range(len(cols)), cols)
        ax.set_title(sigma.replace("sigma=", "pose noise σ = "))
        ax.set_xlabel("agent types in the scene")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel(threshold.upper())
    axes[0, -1].legend(fontsize=8)
    fig.tight_layout()
    return fig
