"""Packs for an evaluation through the runtime: one engine per agent, holding
that agent's pack for every group it belongs to (exported when missing or stale)."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from ..atomic import sha256_file
from ..export.exporter import default_pack_name, export_pack
from ..pack.manifest import PackError, load_manifest
from ..runtime.engine import Engine

__all__ = ["engines_for"]


def _current(pack_dir: Path, fit_dir: Path) -> bool:
    """The pack exists and was exported from exactly this fit's weights."""
    try:
        m = load_manifest(pack_dir)
    except PackError:
        return False
    return m.files.get(m.source.file) == sha256_file(fit_dir / "pair.safetensors")


def engines_for(fit_dirs: dict[str, dict[str, Path]], packs_root: str | Path, root=None, seed: int = 0,
                say: Callable[[str], None] | None = None) -> dict[str, Engine]:
    """``{agent: Engine}`` from ``fit_dirs[group][agent]``; packs live in ``packs_root/GROUP--AGENT``."""
    say = say or (lambda msg: None)
    packs_root = Path(packs_root)
    engines: dict[str, Engine] = {}
    for group, members in fit_dirs.items():
        for agent, fit_dir in members.items():
            name = default_pack_name(agent, group)
            pack_dir = packs_root / name
            if not _current(pack_dir, Path(fit_dir)):
                say(f"exporting {fit_dir} -> {pack_dir}")
                export_pack(fit_dir, pack_dir, name=name, group=group, root=root, seed=seed)
            engines.setdefault(agent, Engine()).load(pack_dir)
    return engines
