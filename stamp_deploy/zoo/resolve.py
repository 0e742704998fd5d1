"""Find an agent model by name: a zoo entry, or ``package.module:factory`` for a user's own."""

from __future__ import annotations

import importlib
import os
import sys

from ..models.agent import check_agent_model

__all__ = ["resolve_agent"]


def resolve_agent(ref: str, zoo=None):
    """The model for ``ref``: a zoo name, or ``pkg.module:factory`` (a callable returning a model).

    A user's model is checked against the agent-model interface before it is
    returned, so a bad factory fails here with the missing methods named.
    """
    if ":" in ref:
        module_name, _, attr = ref.partition(":")
        if os.getcwd() not in sys.path:  # like `python -m`: a module beside the user is found
            sys.path.append(os.getcwd())
        try:
            module = importlib.import_module(module_name)
        except ImportError as exc:
            raise ValueError(f"{ref}: cannot import module {module_name!r} ({exc})") from None
        factory = getattr(module, attr, None)
        if factory is None or not callable(factory):
            raise ValueError(f"{ref}: module {module_name!r} has no callable {attr!r}")
        model = factory()
        try:
            check_agent_model(model, where=ref)
        except TypeError as exc:
            raise ValueError(str(exc)) from None
        return model
    from .registry import load_model

    return load_model(ref, zoo)
