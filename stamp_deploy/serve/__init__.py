"""``stamp serve`` on the KServe Python SDK's ModelServer: REST and gRPC v2, Prometheus metrics (no torch).

The server a KServe ``InferenceService`` runs, with stamp's packs as its models:
each pack ``P`` loaded in an :class:`~stamp_deploy.runtime.engine.Engine` is
served as ``P.adapter`` and ``P.reverter``; every inference runs through
``Engine.run``, so the pack checks stay. The vehicle side (``pack``,
``runtime``) never imports this package, which needs the ``serve`` extra.
Endpoints, rules and running a pack as a KServe ``InferenceService`` on
Kubernetes (``deploy/``): ``docs/formats/serving.md``.

Modules: :mod:`.models` (one pack role as a ``kserve.Model``), :mod:`.repository`
(packs in the model repository, loaded and unloaded whole), :mod:`.dataplane`
(REST request decoding by the rules of :mod:`stamp_deploy.runtime.oip`),
:mod:`.rest` and :mod:`.rpc` (KServe's REST endpoints and gRPC servicer on a
chosen address, the gRPC servicer completed with Triton's repository methods),
:mod:`.triton_messages` (Triton's messages that KServe's gRPC proto lacks or
lays out otherwise), :mod:`.server` (:class:`StampServer`).
"""

from __future__ import annotations

import sys

# kserve.model_server parses sys.argv when it is imported (its own command line); stamp's options are not its.
_argv, sys.argv = sys.argv, sys.argv[:1]
try:
    import kserve  # noqa: F401
    import kserve.model_server  # noqa: F401
finally:
    sys.argv = _argv

from .server import StampServer  # noqa: E402

__all__ = ["StampServer"]
