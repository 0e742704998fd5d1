"""Packs in KServe's model repository: every pack is two models, loaded and unloaded as a whole.

``POST /v2/repository/models/{name}/load`` and ``.../unload`` (REST and gRPC)
take a pack name or either of its model names. An unloaded pack's models stay
in the repository, not ready, so the index lists them and ``load`` brings the
pack back from the folder it was last loaded from (re-checked by the engine).
"""

from __future__ import annotations

import threading
from pathlib import Path

from kserve import ModelRepository
from kserve.errors import ModelNotFound
from kserve.protocol.model_repository_extension import ModelRepositoryExtension

from ..pack.manifest import PackError, load_manifest
from ..runtime.engine import Engine, EngineError
from ..runtime.oip import ROLES, model_names
from .models import PackModel, not_ready

__all__ = ["PackRepository", "RepositoryExtension"]


class PackRepository(ModelRepository):
    """The models of an engine's packs; ``sync`` picks up packs loaded into the engine directly."""

    def __init__(self, engine: Engine):
        super().__init__()
        self.engine = engine
        self._dirs: dict[str, Path] = {}
        self._lock = threading.Lock()
        self.sync()

    def sync(self) -> None:
        """Register the models of every pack the engine holds (and remember the folder it came from)."""
        with self._lock:
            for pack in self.engine.packs.values():
                self._dirs[pack.name] = pack.path
                for role in ROLES:
                    model = self.models.get(f"{pack.name}.{role}")
                    if isinstance(model, PackModel):
                        model.refresh()
                    else:
                        self.update(PackModel(self.engine, pack.name, role))

    def pack_name(self, name: str) -> str:
        """A pack or model name -> the known pack it names (KeyError for others)."""
        if name in self._dirs:
            return name
        pack, dot, role = name.rpartition(".")
        if dot and role in ROLES and pack in self._dirs:
            return pack
        raise KeyError(f"unknown model or pack {name!r} (known packs: {', '.join(sorted(self._dirs)) or 'none'})")

    def load(self, name: str) -> bool:
        """(Re)load the pack ``name`` names from its folder; errors name the folder and what is wrong."""
        pack = self.pack_name(name)
        path = self._dirs[pack]
        try:
            found = load_manifest(path).name
            if found != pack:
                raise PackError(f"{path}: now holds pack {found!r}, not {pack!r}")
            self.engine.load(path)
        except (PackError, EngineError, OSError) as exc:
            raise RuntimeError(f"failed to load {pack!r}: {exc}") from None
        self.sync()
        return True

    def unload(self, name: str) -> None:
        """Unload the pack ``name`` names; idempotent, as in Triton. KeyError for an unknown name."""
        pack = self.pack_name(name)
        try:
            self.engine.unload(pack)
        except EngineError:
            pass  # known but already unloaded
        for model in model_names(pack):
            self.models[model].ready = False


class RepositoryExtension(ModelRepositoryExtension):
    """KServe's repository extension; ``load`` takes a pack or model name and answers 404 for a name never served
    (KServe's answers 503 for any failure and checks the readiness of the name itself, not of the pack's models)."""

    def __init__(self, model_registry: PackRepository):
        super().__init__(model_registry)
        self.packs = model_registry

    async def load(self, model_name: str) -> None:
        try:
            pack = self.packs.pack_name(model_name)
        except KeyError:
            raise ModelNotFound(model_name) from None
        try:
            self.packs.load(pack)
        except RuntimeError as exc:  # the folder no longer holds a loadable pack: named in the message
            raise not_ready(model_name, str(exc)) from None
