"""``stamp export``: a fitted pair -> a pack (see :mod:`stamp_deploy.pack.manifest`).

Three steps, each usable alone with scenes of one's own: making the ONNX
graphs and twins (:mod:`.make`), checking the twins' task metric against fp32
(:mod:`.check`) and writing the pack folder (:mod:`.write`). :func:`export_pack`
runs them on the embedded world's scenes; :func:`ensure_pack` exports only
when a pack is missing or stale.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

from ..atomic import sha256_file
from ..cfa.job import fit_dir_name
from ..pack.manifest import Manifest, PackError, load_manifest
from ..world.dataset import first_scenes
from .check import check_twin, record_golden_check
from .guard_profile import GUARD_SCENES, calibrate_guard, calibration_scenes
from .make import load_fitted_pair, make_pack, make_twin
from .quantize import calibration_features
from .write import check_pack_name, check_sign_key, write_pack

__all__ = ["export_pack", "default_pack_name", "PACKS_ROOT", "pack_current", "ensure_pack"]

PACKS_ROOT = Path("exports") / "packs"


def default_pack_name(agent_ref: str, group: str) -> str:
    return f"{group}--{fit_dir_name(agent_ref)}"


def export_pack(
    fit_dir: str | Path,
    out_dir: str | Path | None = None,
    name: str | None = None,
    group: str | None = None,
    fp16: bool = False,
    int8: bool = False,
    calib_scenes: int = 32,
    triton: bool = False,
    sign_key: str | Path | None = None,
    golden_samples: int = 2,
    task_scenes: int = 50,
    guard_scenes: int = GUARD_SCENES,
    guard_members: Sequence[str | Path] = (),
    root: str | Path | None = None,
    seed: int = 0,
    zoo=None,
    stage: Callable[[str], None] | None = None,
) -> Manifest:
    """Export the pair in ``fit_dir`` as a pack in ``out_dir`` (default ``exports/packs/NAME``); returns its manifest.

    ``group`` names the collaboration group the pack is for (default: the
    protocol's name). With ``fp16``, fp16-weight twins are added and their
    task metric on ``task_scenes`` test scenes must be within 0.005 of the
    fp32 pack's, or the export fails. With ``int8``, int8 QDQ twins are added
    (:mod:`.quantize`), calibrated on ``calib_scenes`` training scenes; their
    task metric must be within 0.01 of the fp32 pack's. The guard against
    faulty senders is calibrated on ``guard_scenes`` validation scenes
    (:mod:`.guard_profile`) and its profile recorded in the manifest: on the
    clean messages of this pair and of the group's other members' pairs, the
    fit folders ``guard_members`` (this pair's alone without them). The
    scenes are the embedded world's (``root``, ``seed``), generated where missing.
    """
    stage = stage or (lambda msg: None)
    loaded = load_fitted_pair(fit_dir, zoo)
    group = group or loaded.card.name
    name = check_pack_name(name or default_pack_name(loaded.fit["agent"]["ref"], group))
    check_sign_key(sign_key)
    stage("golden samples from the test split")
    if int8 and calib_scenes < 1:
        raise ValueError(f"calib_scenes must be >= 1, got {calib_scenes}")
    test = first_scenes("test", max(golden_samples, task_scenes if fp16 or int8 else 0), root, seed)
    made = make_pack(loaded, test[:golden_samples], stage)
    members = _guard_members(loaded, guard_members, zoo)
    val = calibration_scenes(guard_scenes, root, seed)
    stage(f"guard profile from the group's clean traffic on {len(val)} validation scenes")
    made.guard = calibrate_guard(loaded.fit["agent"]["ref"], members, val).to_dict()
    fp32_metrics = None  # measured once, by the first twin's check
    if fp16:
        stage("fp16 twins and their task metric")
        make_twin(made, "fp16")
        fp32_metrics = check_twin(made, "fp16", loaded, test[:task_scenes])["fp32"]
    if int8:
        stage(f"int8 twins: calibrating on {calib_scenes} training scenes")
        make_twin(
            made,
            "int8",
            calibration_features(loaded.agent, loaded.protocol, first_scenes("train", calib_scenes, root, seed)),
        )
        stage("int8 task metric against fp32")
        check_twin(made, "int8", loaded, test[:task_scenes], reference=fp32_metrics)
        record_golden_check(made, "int8")
    out_dir = Path(out_dir) if out_dir is not None else PACKS_ROOT / name
    return write_pack(out_dir, loaded, made, name, group, triton=triton, sign_key=sign_key, stage=stage)


def pack_current(pack_dir: str | Path, fit_dir: str | Path, precision: str = "fp32") -> bool:
    """The pack exists, was exported from exactly this fit's weights and has the models of ``precision``."""
    try:
        m = load_manifest(pack_dir)
    except PackError:
        return False
    if precision != "fp32" and f"adapter.{precision}" not in m.models:
        return False
    if m.guard is None:
        return False  # exported without a guard (a profile of other tests fails the manifest's own validation)
    return m.files.get(m.source.file) == sha256_file(Path(fit_dir) / "pair.safetensors")


def ensure_pack(
    fit_dir: str | Path,
    packs_root: str | Path,
    agent: str,
    group: str,
    precision: str = "fp32",
    root=None,
    seed: int = 0,
    say: Callable[[str], None] | None = None,
    members: Sequence[str | Path] = (),
    guard_scenes: int = GUARD_SCENES,
) -> Path:
    """``packs_root/GROUP--AGENT``: the pack of the pair in ``fit_dir`` with the models of ``precision``
    (``fp32``, ``fp16`` or ``int8``), exported first when missing or stale (told to ``say``); ``members``: the
    fit folders of the group's other members, whose messages calibrate the pack's guard on ``guard_scenes``
    validation scenes."""
    name = default_pack_name(agent, group)
    pack_dir = Path(packs_root) / name
    if not pack_current(pack_dir, fit_dir, precision):
        twins = "" if precision == "fp32" else f" with {precision} twins"
        (say or (lambda msg: None))(
            f"exporting {fit_dir}{twins} -> {pack_dir}; its guard calibrated on {guard_scenes} validation scenes"
        )
        export_pack(
            fit_dir,
            pack_dir,
            name=name,
            group=group,
            fp16=precision == "fp16",
            int8=precision == "int8",
            guard_scenes=guard_scenes,
            guard_members=members,
            root=root,
            seed=seed,
        )
    return pack_dir


def _guard_members(loaded, fit_dirs: Sequence[str | Path], zoo) -> dict:
    """``{agent ref: (agent model, pair)}`` of this pair and of the fits ``fit_dirs`` (the group's other members), each
    checked to be fitted against the same protocol; this pair alone without ``fit_dirs``."""
    members, mine = {loaded.fit["agent"]["ref"]: (loaded.agent, loaded.pair)}, Path(loaded.fit_dir).resolve()
    for d in fit_dirs:
        if Path(d).resolve() == mine:
            continue
        other = load_fitted_pair(d, zoo)
        if other.fit["protocol"]["weights_sha256"] != loaded.fit["protocol"]["weights_sha256"]:
            raise ValueError(
                f"guard member {d}: fitted against protocol {other.fit['protocol']['name']!r} "
                f"({other.fit['protocol']['weights_sha256'][:12]}), this pair against "
                f"{loaded.fit['protocol']['name']!r} ({loaded.fit['protocol']['weights_sha256'][:12]})"
            )
        members[other.fit["agent"]["ref"]] = (other.agent, other.pair)
    return members
