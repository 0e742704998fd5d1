"""The Python front door: the handful of calls a user needs, each one line over the library.

``import stamp_deploy as sd`` gives them (loaded on first use, so ``import stamp_deploy`` stays light and the
torch-free runtime never pulls torch in). The whole flow, as the test suite runs it (tests/test_front_door.py,
with a temporary working folder and data root)::

    >>> import stamp_deploy as sd
    >>> agent = sd.load_model("agent4-lidar-pillars-pyramid-dynamic")
    >>> agent.feature_spec.shape, agent.main_metric
    ((96, 32, 32), 'iou/vehicle')
    >>> fit = sd.fit_pair("agent4-lidar-pillars-pyramid-dynamic", "protocol", "fits/agent4-lidar-pillars-pyramid-dynamic",
    ...                   epochs=1, train_samples=2, val_samples=2, hidden=16, blocks=1)
    >>> manifest = sd.export_pack(fit, "packs/agent4")
    >>> sorted(manifest.models)
    ['adapter', 'reverter', 'reverter_warp']
    >>> sd.verify_pack("packs/agent4")["ok"]
    True
    >>> engine = sd.open_engine("packs/agent4", accept_unsigned=True)  # no group credential here: unsigned messages
    >>> import numpy as np
    >>> sent = engine.broadcast("protocol", np.zeros((1, 96, 32, 32), np.float32), sender="cav-7", pose=[0, 0, 0, 0, 0, 0])
    >>> frame = engine.receive([sent.wire], ego_pose=[0, 0, 0, 0, 0, 0])  # one call per frame, every message judged
    >>> frame.verdicts[0].reason  # a map of zeros is no protocol feature: the pack's guard refuses it
    'guard:atypical'
    >>> frame.features.shape  # the accepted messages, reverted and warped into the ego's frame
    (0, 96, 32, 32)
    >>> fit3 = sd.fit_pair("agent3-lidar-pillars-pyramid-static", "protocol", "fits/agent3-lidar-pillars-pyramid-static",
    ...                    epochs=1, train_samples=2, val_samples=2, hidden=16, blocks=1)
    >>> result = sd.evaluate_hetero(fits="fits", agents=["agent3-lidar-pillars-pyramid-static",
    ...                             "agent4-lidar-pillars-pyramid-dynamic"], samples=2, sigmas=[0.0])
    >>> sorted(result["sigma=0.0"])
    ['STAMP', 'collab w/o CFA', 'non-collab']
    >>> sorted(result["sigma=0.0"]["STAMP"])
    ['agent3-lidar-pillars-pyramid-static', 'agent4-lidar-pillars-pyramid-dynamic']
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

__all__ = ["load_model", "fit_pair", "export_pack", "verify_pack", "open_engine", "evaluate_hetero"]


def load_model(ref: str, zoo=None):
    """A zoo model by name (``stamp zoo list``), or your own as ``package.module:factory`` (a callable returning an
    object with the agent-model interface, checked here): the frozen model an adapter/reverter pair is fitted to."""
    from .zoo.resolve import resolve_agent

    return resolve_agent(ref, zoo)


def fit_pair(
    agent: str,
    protocol: str = "protocol",
    out: str | Path | None = None,
    *,
    train_samples: int = 100,
    val_samples: int = 50,
    root=None,
    seed: int = 0,
    **recipe,
) -> Path:
    """Fit ``agent``'s adapter/reverter pair against ``protocol`` (what ``stamp fit-adapter`` does) and return the fit
    folder (``pair.safetensors`` + ``fit.json``; default ``exports/fits/PROTOCOL/AGENT``). ``recipe`` holds the fields
    of :class:`~stamp_deploy.cfa.fit.FitRecipe` (epochs, lr, hidden, blocks, loss, revert_context, ...); the train and
    val splits of the simulated world are generated when missing. An interrupted fit resumes."""
    from .cfa.fit import FitRecipe
    from .cfa.job import default_fit_dir, fit_adapter

    fit_recipe = FitRecipe(**recipe)
    out = Path(out) if out is not None else default_fit_dir(agent, protocol, fit_recipe)
    fit_adapter(
        agent, protocol, out, fit_recipe, train_samples=train_samples, val_samples=val_samples, root=root, seed=seed
    )
    return out


def export_pack(fit_dir: str | Path, out: str | Path | None = None, **options):
    """Export the pair in ``fit_dir`` as a pack (two ONNX files, golden samples, manifest; what ``stamp export`` does)
    and return its validated manifest. ``options``: name, group, fp16, int8, triton, sign_key, golden_samples,
    task_scenes, root, seed (see :func:`stamp_deploy.export.exporter.export_pack`)."""
    from .export.exporter import export_pack as _export

    return _export(fit_dir, out, **options)


def verify_pack(pack_dir: str | Path, trust: str | Path | None = None, **options) -> dict:
    """The ``stamp verify`` report of a group or agent pack: integrity, signature (with ``trust``, a public key),
    torch/ONNX parity; ``report["ok"]`` is the verdict."""
    from .export.verify import verify_pack as _verify

    return _verify(pack_dir, trust, **options)


def open_engine(*packs: str | Path, threads: int = 2, trust: str | Path | None = None, **options):
    """An onnxruntime :class:`~stamp_deploy.runtime.engine.Engine` (no torch) with ``packs`` loaded: it adapts and
    broadcasts the vehicle's features as wire messages, and reverts and warps the messages it receives."""
    from .runtime.engine import Engine

    engine = Engine(threads=threads, trust=trust, **options)
    for pack in packs:
        engine.load(pack)
    return engine


def evaluate_hetero(
    fits: str | Path | None = None,
    *,
    samples: int | None = None,
    sigmas: Sequence[float] = (0.0, 0.2, 0.4),
    split: str = "test",
    root=None,
    seed: int = 0,
    **setting,
) -> dict:
    """The paper's heterogeneous table (what ``stamp eval hetero`` computes): ``{"sigma=S": {row: {ego: metrics}}}`` for
    non-collab, collab w/o CFA and STAMP, on the first ``samples`` scenes of ``split``. ``setting`` holds the options
    of :func:`~stamp_deploy.evaluate.setting.hetero_setting` (agents, egos, groups, variants, runtime, wire, ...)."""
    from .evaluate.setting import hetero_setting, run_hetero

    run = hetero_setting(fits=fits, root=root, seed=seed, **setting)
    return run_hetero(run, split=split, samples=samples, sigmas=sigmas, root=root, seed=seed)
