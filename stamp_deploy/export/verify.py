"""``stamp verify``: a pack's integrity, then torch/ONNX parity, as one report (group packs and agent packs).

The integrity checks (:mod:`stamp_deploy.pack.integrity`) need no torch; parity imports the training side only
when it runs, so ``parity=False`` is what a vehicle without it can check."""

from __future__ import annotations

from pathlib import Path

from ..pack.integrity import check_agent_pack, check_pack
from ..pack.manifest import PackError, pack_kind

__all__ = ["verify_pack", "verify_report"]


def verify_pack(
    pack_dir: str | Path,
    trust: str | Path | None = None,
    task_scenes: int = 50,
    root=None,
    seed: int = 0,
    parity: bool = True,
) -> dict:
    """The verification report of the pack in ``pack_dir`` (JSON-ready): ``ok``, ``kind``, ``integrity`` (digests,
    files, ONNX graphs against the manifest, the signature by ``trust`` when given), ``parity`` (golden samples and
    the torch model against onnxruntime), and for int8 twins their task metric measured now on ``task_scenes`` test
    scenes. ``parity=False`` checks the integrity alone (no torch): ``parity`` is then None and ``ok`` the
    integrity's."""
    return verify_report(pack_dir, trust, task_scenes, root, seed, parity)[0]


def verify_report(
    pack_dir: str | Path,
    trust: str | Path | None = None,
    task_scenes: int = 50,
    root=None,
    seed: int = 0,
    parity: bool = True,
):
    """``(report, manifest)``: :func:`verify_pack`'s report and the validated manifest (None when unreadable)."""
    try:
        kind = pack_kind(pack_dir)
    except PackError:
        kind = "pair"  # check_pack reports what is wrong with the manifest
    if not parity:
        report = _integrity_report(pack_dir, trust, kind)
    elif kind == "agent":
        report = _agent_report(pack_dir, trust)
    else:
        report = _pair_report(pack_dir, trust, task_scenes, root, seed)
    manifest = report.pop("manifest")
    parity_ok = report.get("parity", {}).get("ok", False) if parity else True
    report["ok"] = report["integrity"]["ok"] and parity_ok and report.get("int8_task_metric", {}).get("ok", True)
    return report, manifest


def _integrity_report(pack_dir, trust, kind: str) -> dict:
    manifest, problems = (check_agent_pack if kind == "agent" else check_pack)(pack_dir, trust)
    return {
        "pack": str(pack_dir),
        **({"kind": "agent"} if kind == "agent" else {}),
        "integrity": {"ok": not problems, "problems": problems},
        "manifest": manifest,
        "parity": None,
        "signed": trust is not None,
    }


def _pair_report(pack_dir, trust, task_scenes: int, root, seed: int) -> dict:
    from .parity import int8_task_report, parity_report

    manifest, problems = check_pack(pack_dir, trust)
    report: dict = {
        "pack": str(pack_dir),
        "integrity": {"ok": not problems, "problems": problems},
        "manifest": manifest,
    }
    if manifest is None or problems:
        return report
    report["parity"] = parity_report(pack_dir, manifest)
    if manifest.fp16:
        report["fp16_task_metric"] = manifest.fp16["task_metric"]
    if "adapter.int8" in manifest.models:
        report["int8_task_metric"] = int8_task_report(pack_dir, manifest, scenes=task_scenes, root=root, seed=seed)
    report["signed"] = trust is not None
    return report


def _agent_report(pack_dir, trust) -> dict:
    from .agent_pack import agent_parity_report

    manifest, problems = check_agent_pack(pack_dir, trust)
    report: dict = {
        "pack": str(pack_dir),
        "kind": "agent",
        "integrity": {"ok": not problems, "problems": problems},
        "manifest": manifest,
    }
    if manifest is not None and not problems:
        report["parity"] = agent_parity_report(pack_dir, manifest)
        report["signed"] = trust is not None
    return report
