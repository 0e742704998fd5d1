"""stamp: Scalable Task- And Model-agnostic collaborative Perception, as a toolkit.

``import stamp_deploy as sd`` is the front door (:mod:`stamp_deploy.api`): ``sd.load_model``, ``sd.fit_pair``,
``sd.export_pack``, ``sd.verify_pack``, ``sd.open_engine``, ``sd.evaluate_hetero``. They load on first use, so
importing the package (or its torch-free ``pack`` and ``runtime``) imports no torch. The layers and contracts are
in docs/design.md.
"""

from .version import __version__

_FRONT_DOOR = ("load_model", "fit_pair", "export_pack", "verify_pack", "open_engine", "evaluate_hetero")
__all__ = ["__version__", *_FRONT_DOOR]


def __getattr__(name: str):
    if name in _FRONT_DOOR:
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module 'stamp_deploy' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_FRONT_DOOR])
