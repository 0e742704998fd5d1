"""onnxruntime sessions for the whole process (no torch).

onnxruntime has one process-wide choice to make: either every session owns
its threads, or all sessions share one global thread pool (what an engine with
many packs wants: 100 sessions would otherwise start 300 threads). Once the
global pool exists, a session asking for its own threads fails to load. Every
session of stamp is therefore made here, and follows whichever mode the
process is in.
"""

from __future__ import annotations

import threading
from pathlib import Path

import onnxruntime as ort

__all__ = ["use_global_pool", "global_pool_threads", "new_session", "ORT_ERRORS"]

# What a session's run may raise: onnxruntime's own exception classes (none of them a RuntimeError), and the
# RuntimeError and MemoryError of its Python binding.
ORT_ERRORS = tuple(
    c for c in vars(ort.capi.onnxruntime_pybind11_state).values() if isinstance(c, type) and issubclass(c, Exception)
) + (RuntimeError, MemoryError)

_LOCK = threading.Lock()
_POOL_THREADS: int | None = None


def use_global_pool(threads: int) -> int:
    """Create the global intra-op pool once (later calls keep the first size); returns its size.

    The same call registers one shared CPU arena allocator for the process:
    sessions on the global pool allocate their activations from it instead of
    each keeping an arena of its own (which costs ~15 MiB per pack at the
    zoo's shapes once every model has run).
    """
    global _POOL_THREADS
    with _LOCK:
        if _POOL_THREADS is None:
            ort.set_global_thread_pool_sizes(intra_op_num_threads=int(threads), inter_op_num_threads=1)
            info = ort.OrtMemoryInfo("Cpu", ort.OrtAllocatorType.ORT_ARENA_ALLOCATOR, 0, ort.OrtMemType.DEFAULT)
            ort.create_and_register_allocator(info, ort.OrtArenaCfg({"arena_extend_strategy": 1}))
            _POOL_THREADS = int(threads)
        return _POOL_THREADS


def global_pool_threads() -> int | None:
    return _POOL_THREADS


def new_session(
    model: bytes | str | Path,
    threads: int = 1,
    optimization: ort.GraphOptimizationLevel = ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
    profile: str | None = None,
) -> ort.InferenceSession:
    """A CPU session on the global pool if there is one, else with ``threads`` of its own. ``profile``: a file
    prefix for onnxruntime's profiler (per-node times; ``end_profiling()`` returns the JSON file)."""
    opts = ort.SessionOptions()
    opts.graph_optimization_level = optimization
    if profile is not None:
        opts.enable_profiling = True
        opts.profile_file_prefix = profile
    if _POOL_THREADS is not None:
        opts.use_per_session_threads = False
        opts.add_session_config_entry("session.use_env_allocators", "1")
    else:
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
    data = model if isinstance(model, bytes) else str(model)
    return ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])
