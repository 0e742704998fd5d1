"""``stamp fit-adapter``: everything around :func:`fit_pair` — resolving the
agent and protocol, the paired data, the feature caches — checked before any
training starts; and what "a finished, valid fit" means (:func:`fit_status`)."""

from __future__ import annotations

import json
from contextlib import nullcontext
from pathlib import Path
from typing import Callable

from ..zoo.registry import ZooError, load_card, load_model
from ..zoo.resolve import resolve_agent
from .cache import EncoderFeatures, FeatureCache, default_cache_root
from .distributed import Ranks, check_batch_size, steps_per_epoch
from .fit import FitRecipe, fit_pair
from .paired_data import load_paired_data
from .record import FIT_JSON, read_fit
from .translator import AdapterReverterPair

__all__ = ["FITS_ROOT", "default_fit_dir", "fit_adapter", "fit_dir_name", "fit_status", "load_protocol", "load_pair"]


def load_protocol(name: str, zoo=None):
    """(card, model) of a zoo protocol; an agent card or unknown name is refused."""
    card = load_card(name, zoo)
    if card.kind != "protocol":
        raise ZooError(f"{name!r} is a zoo {card.kind}, not a protocol; protocols: see `stamp zoo list`")
    return card, load_model(card)


def fit_dir_name(agent_ref: str) -> str:
    """The folder name of an agent's fit inside a fits folder (``FITS/<name>/fit.json``)."""
    return agent_ref.replace(":", ".")


FITS_ROOT = Path("exports") / "fits"


# folder-name abbreviations of the loss weights (default_fit_dir)
WEIGHT_SHORT = {
    "feature_adapt": "fa",
    "feature_revert": "fr",
    "feature_cycle": "fc",
    "decision_adapt": "da",
    "decision_revert": "dr",
}


def default_fit_dir(agent_ref: str, protocol: str, recipe=None) -> Path:
    """Where ``stamp fit-adapter`` writes without ``--out``: ``exports/fits/<protocol>[-<variant>...]/<agent>``.

    The paper's pair and losses (``FitRecipe()``'s loss, kind, hidden, blocks,
    revert context and loss weights) get the plain protocol folder; a recipe
    that changes any of them gets its own (``-feature``, ``-conv1x1``, ``-h32``,
    ``-b1``, ``-ego``, ``-fr0`` for ``feature_revert`` 0, ...), so an ablation
    never overwrites the real pair. Schedule settings (epochs, learning rate,
    batch size, seed) do not name a variant.
    """
    from .fit import FitRecipe

    r, paper = recipe or FitRecipe(), FitRecipe()
    parts = [protocol]
    if r.loss != paper.loss:
        parts.append(r.loss)
    if r.kind != paper.kind:
        parts.append(r.kind)
    if r.hidden != paper.hidden:
        parts.append(f"h{r.hidden}")
    if r.blocks != paper.blocks:
        parts.append(f"b{r.blocks}")
    if r.revert_context != paper.revert_context:
        parts.append(r.revert_context)
    for name, short in WEIGHT_SHORT.items():
        w = getattr(r.weights, name)
        if w != getattr(paper.weights, name):
            parts.append(f"{short}{w:g}")
    return FITS_ROOT / "-".join(parts) / fit_dir_name(agent_ref)


def load_pair(fit_dir: str | Path, agent=None, protocol_card=None) -> tuple[AdapterReverterPair, dict]:
    """The fitted pair and fit.json of a ``stamp fit-adapter`` output folder.

    With ``agent`` (the model the pair will serve) and ``protocol_card``, a fit
    made for other weights (a retrained agent or protocol) is refused: its pair
    would translate features that no longer exist.
    """
    from ..models.train import load_weights
    from .cache import model_digest

    d = Path(fit_dir)
    fit_json = d / FIT_JSON
    if not fit_json.exists():
        raise FileNotFoundError(f"{fit_json}: no fit.json (not a finished `stamp fit-adapter` folder)")
    fit = read_fit(fit_json).to_dict()  # a ValueError naming the file and the field when it is not a fit.json
    config = fit["pair"]
    redo = (
        f"refit with `stamp fit-adapter {fit.get('agent', {}).get('ref', 'AGENT')} "
        f"--protocol {fit.get('protocol', {}).get('name', 'PROTOCOL')} --out {d}`"
    )
    if agent is not None and fit["agent"]["sha256"] != model_digest(agent):
        raise ValueError(
            f"{fit_json}: the pair was fitted for other weights of {fit['agent']['ref']} "
            f"(model digest {fit['agent']['sha256'][:12]}, now {model_digest(agent)[:12]}); {redo}"
        )
    if protocol_card is not None and fit["protocol"].get("weights_sha256") != protocol_card.protocol.get(
        "weights_sha256"
    ):
        raise ValueError(
            f"{fit_json}: the pair was fitted against protocol weights {str(fit['protocol'].get('weights_sha256'))[:12]}, "
            f"the zoo's {protocol_card.name} is {str(protocol_card.protocol.get('weights_sha256'))[:12]}; {redo}"
        )
    pair = AdapterReverterPair.from_config(config)
    load_weights(pair, d / "pair.safetensors")
    pair.eval()
    return pair, fit


def fit_status(fit_dir: str | Path, agent, protocol_card, recipe: FitRecipe, data: dict) -> str | None:
    """None when ``fit_dir`` holds a finished fit that is still valid (:func:`load_pair` accepts it for
    these weights) and was made with this recipe on this data; else why it must be (re)fitted."""
    d = Path(fit_dir)
    if not (d / FIT_JSON).exists():
        state = d / ".checkpoint" / "state.json"
        if state.exists():
            try:
                return f"interrupted after epoch {json.loads(state.read_text())['epoch']}: resuming"
            except (json.JSONDecodeError, KeyError, TypeError):
                return "interrupted: resuming"
        return "not fitted yet"
    try:
        _, fit = load_pair(d, agent, protocol_card)
    except (ValueError, FileNotFoundError) as exc:
        return f"stale, refitting ({str(exc).split('; refit')[0]})"
    if fit.get("recipe") != json.loads(json.dumps(recipe.to_dict())):
        return "fitted with another recipe: refitting"
    content = lambda d: {k: v for k, v in (d or {}).items() if k != "root"}  # noqa: E731  (a moved OPV2V folder is the same data)
    if content(fit.get("data")) != content(data):
        return "fitted on other data: refitting"
    return None


def _refuse_what_cannot_work(agent, protocol, recipe: FitRecipe, ranks: Ranks) -> None:
    """Raise before any time is spent when the agent's features cannot be resized to the protocol's,
    the recipe's pair cannot be built, or the batch size does not split over the ranks."""
    agent.feature_spec.check_resizable_to(protocol.feature_spec)
    AdapterReverterPair(
        agent.feature_spec, protocol.feature_spec, hidden=recipe.hidden, blocks=recipe.blocks, kind=recipe.kind
    )
    check_batch_size(recipe.batch_size, ranks)


def _build_feature_caches(
    agent,
    agent_name: str,
    protocol,
    protocol_name: str,
    data,
    cache_root: Path,
    feature_cache: bool,
    ranks: Ranks,
    stage: Callable,
    notice: Callable[[str], None] | None,
) -> dict:
    """The local and protocol features of the train and val scenes, built (or read back), each as a stage;
    ``notice`` hears about stale caches. Keys in the order fit.json's feature_cache records:
    local_train, protocol_train, local_val, protocol_val."""
    splits = {"train": data.train, "val": data.val}
    caches = {}
    for split, scenes in splits.items():
        for who, model, name in (("local", agent, agent_name), ("protocol", protocol, protocol_name)):
            caches[f"{who}_{split}"] = (
                FeatureCache(cache_root, model, name, data.cache_ids[split], split, len(scenes))
                if feature_cache
                else EncoderFeatures(model, scenes)
            )
    for key, cache in caches.items():
        if notice and ranks.is_main:
            for reason in cache.stale():
                notice(f"stale feature cache {reason}")
        scenes = splits[key.split("_")[1]]
        with stage(f"features {key.replace('_', ' ')}", len(scenes)) as advance:
            cache.build(scenes, progress=advance, ranks=ranks)
    return caches


def fit_identity(
    agent_ref: str, agent, agent_digest: str, protocol_name: str, protocol_identity: dict, protocol, data_identity: dict
) -> dict:
    """What fit.json records of who was fitted against what: the agent (``agent_digest``: its weights' digest), the
    protocol (``protocol_identity``: its id, version and weights digest) and the paired data."""
    return {
        "agent": {
            "ref": agent_ref,
            "sha256": agent_digest,
            "feature_spec": agent.feature_spec.to_dict(),
            "task": getattr(agent, "task", None),
            "main_metric": agent.main_metric,
        },
        "protocol": {"name": protocol_name, **protocol_identity, "feature_spec": protocol.feature_spec.to_dict()},
        "data": data_identity,
    }


def fit_adapter(
    agent_ref: str,
    protocol_name: str,
    out_dir: str | Path,
    recipe: FitRecipe = FitRecipe(),
    train_samples: int = 100,
    val_samples: int = 50,
    root: str | Path | None = None,
    seed: int = 0,
    cache_root: str | Path | None = None,
    zoo=None,
    stage: Callable[[str, int], object] | None = None,
    opv2v: str | Path | None = None,
    feature_cache: bool = True,
    ranks: Ranks | None = None,
    notice: Callable[[str], None] | None = None,
) -> dict:
    """Fit agent ``agent_ref``'s pair against ``protocol_name``; returns fit.json's content.

    ``stage(description, total)`` may return a context manager yielding an
    ``advance(n, info=None)`` callable (a progress bar) for each stage: data,
    feature caches, and the fit itself (whose ``info`` carries the losses).
    ``opv2v``: fit on an OPV2V-layout folder instead of the simulated world.
    ``feature_cache=False`` runs the frozen encoders at every step instead
    (the baseline the cache is measured against). ``ranks``: this process's
    place in a torchrun job (:func:`~stamp_deploy.cfa.distributed.init_from_env`).
    ``notice(text)`` hears about stale feature caches that are not used.
    """
    ranks = ranks or Ranks()
    stage = stage or (lambda desc, total: nullcontext(lambda n=1, info=None: None))
    proto_card, protocol = load_protocol(protocol_name, zoo)
    agent = resolve_agent(agent_ref, zoo)
    _refuse_what_cannot_work(agent, protocol, recipe, ranks)

    data = load_paired_data(opv2v, root, seed, train_samples, val_samples, ranks, stage)
    if ranks.device.type != "cpu":
        agent.to(ranks.device)
        protocol.to(ranks.device)

    cache_root = Path(cache_root) if cache_root else default_cache_root()
    caches = _build_feature_caches(
        agent, fit_dir_name(agent_ref), protocol, protocol_name, data, cache_root, feature_cache, ranks, stage, notice
    )
    identity = fit_identity(
        agent_ref, agent, caches["local_train"].digest, protocol_name, proto_card.protocol, protocol, data.identity
    )
    steps = recipe.epochs * steps_per_epoch(len(data.train), recipe.batch_size, ranks)
    with stage(f"fit {agent_ref} -> {protocol_name}", steps) as advance:
        return fit_pair(
            agent,
            protocol,
            data.train_labels,
            data.val_labels,
            caches,
            recipe,
            out_dir,
            identity,
            progress=lambda k, parts: advance(k, " ".join(f"{n} {v:.3f}" for n, v in parts.items())),
            ranks=ranks,
        )
