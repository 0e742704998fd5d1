"""Data-parallel fitting on torch.distributed, launched by ``torchrun``.

``torchrun`` starts one process per rank and gives each its place in the job
through environment variables (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
``MASTER_ADDR``/``MASTER_PORT``); :func:`init_from_env` joins the process
group from them (``env://``): gloo on CPU, nccl when GPUs are present. Without
those variables the process is a single rank and nothing distributed runs, so
the plain ``stamp fit-adapter`` path is untouched.

Every rank of a fit sees the *same global batches* as a single process: the
epoch order is a :class:`~torch.utils.data.distributed.DistributedSampler`
permutation seeded with ``seed * 1000 + epoch`` -- the very permutation of
:func:`stamp_deploy.models.train.run_epochs` -- and rank ``r`` takes every
``world_size``-th index of it, so global batch ``k`` is positions
``[k*B, (k+1)*B)`` of that order, split over the ranks (``B`` the recipe's
batch size, a multiple of the number of processes). The pair is wrapped in
:class:`~torch.nn.parallel.DistributedDataParallel`, which averages the
gradients; rank 0 alone writes checkpoints and results.

A job ends with :func:`shutdown`, which must leave no process group and no
gloo thread behind: a gloo worker thread that frees its last collective's
tensors once the interpreter has begun to finalize asks for the GIL, and
CPython ends the thread there, inside a C++ destructor (``terminate called
without an active exception``, SIGABRT, after the fit has been written).
``destroy_process_group`` frees the group, joining those threads, only when
nothing else references it, and ``torch.distributed.nn.functional`` binds
``group.WORLD`` into its functions' default arguments when it is imported;
torch imports it lazily (through ``torch._dynamo``, e.g. when the first
optimizer is built), so imported after ``init_process_group`` it would hold
the group, and its threads, until exit. This module imports it before
:func:`init_from_env` makes the group, and :func:`shutdown` checks that the
group is gone.
"""

from __future__ import annotations

import gc
import math
import os
import warnings
import weakref
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Callable

import torch
import torch.distributed as dist
import torch.distributed.nn.functional  # before any process group exists (module docstring)
from torch.utils.data import BatchSampler
from torch.utils.data.distributed import DistributedSampler

from ..models.train import run_epochs

__all__ = [
    "Ranks",
    "BACKENDS",
    "launched_by_torchrun",
    "init_from_env",
    "shutdown",
    "epoch_batches",
    "check_batch_size",
    "steps_per_epoch",
    "run_epochs_distributed",
]

BACKENDS = ("auto", "gloo", "nccl")
TIMEOUT_ENV = "STAMP_DIST_TIMEOUT_S"  # collectives wait this long for a slow rank (cache builds can be long)
DEFAULT_TIMEOUT_S = 4 * 3600


@dataclass(frozen=True)
class Ranks:
    """This process's place in a data-parallel job (one rank and no process group by default)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str | None = None  # None: a single process, no process group
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def distributed(self) -> bool:
        return self.backend is not None

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.distributed:
            dist.barrier()

    def broadcast(self, obj):
        """Rank 0's ``obj`` on every rank (picklable objects)."""
        if not self.distributed:
            return obj
        box = [obj if self.is_main else None]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def gather(self, obj) -> list | None:
        """Every rank's ``obj``, in rank order, on rank 0 (None elsewhere)."""
        if not self.distributed:
            return [obj]
        out = [None] * self.world_size if self.is_main else None
        dist.gather_object(obj, out, dst=0)
        return out

    def sum(self, values: list[float]) -> list[float]:
        """Element-wise sum over the ranks (float64)."""
        if not self.distributed:
            return [float(v) for v in values]
        t = torch.tensor(values, dtype=torch.float64, device=self.device)
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
        return t.tolist()

    def mean(self, values: dict[str, float]) -> dict[str, float]:
        """Mean over the ranks of each value (the same keys on every rank)."""
        if not self.distributed:
            return dict(values)
        keys = list(values)
        sums = self.sum([values[k] for k in keys])
        return {k: s / self.world_size for k, s in zip(keys, sums)}

    def describe(self) -> dict:
        return {"processes": self.world_size, "backend": self.backend}


def launched_by_torchrun() -> bool:
    return "RANK" in os.environ and "WORLD_SIZE" in os.environ and "MASTER_ADDR" in os.environ


def init_from_env(backend: str = "auto") -> Ranks:
    """Join torchrun's process group (``env://``); a single :class:`Ranks` when not launched by torchrun.

    ``backend="auto"``: nccl when CUDA is available (each rank on GPU
    ``LOCAL_RANK``), else gloo.
    """
    if backend not in BACKENDS:
        raise ValueError(f"--backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if not launched_by_torchrun():
        return Ranks()
    if backend == "auto":
        backend = "nccl" if torch.cuda.is_available() else "gloo"
    if backend == "nccl" and not torch.cuda.is_available():
        raise ValueError("--backend nccl needs CUDA GPUs; none is available here (use gloo)")
    local_rank = int(os.environ.get("LOCAL_RANK", 0))
    device = torch.device("cpu")
    if backend == "nccl":
        torch.cuda.set_device(local_rank)
        device = torch.device("cuda", local_rank)
    if not dist.is_initialized():
        timeout = timedelta(seconds=float(os.environ.get(TIMEOUT_ENV) or DEFAULT_TIMEOUT_S))
        kwargs = {"device_id": device} if backend == "nccl" else {}
        dist.init_process_group(backend, init_method="env://", timeout=timeout, **kwargs)
    return Ranks(dist.get_rank(), dist.get_world_size(), local_rank, dist.get_backend(), device)


def shutdown(ranks: Ranks, barrier: bool = False) -> bool:
    """Destroy the process group of a torchrun job (nothing in a single process); True when it is freed.

    ``barrier``: wait for every rank first (a job that ended well: no rank
    tears its connections down while another still uses them; a failed job
    skips it, as the other ranks may never arrive). The group is freed, and
    its gloo threads joined, only if nothing else still holds it; if something
    does, a RuntimeWarning says so, since those threads would then meet the
    interpreter's finalization.
    """
    if not (ranks.distributed and dist.is_initialized()):
        return True
    if barrier:
        dist.barrier()
    group = weakref.ref(dist.group.WORLD)
    dist.destroy_process_group()
    if group() is not None:
        gc.collect()  # a reference cycle (a module, a traceback) may be all that holds it
    if group() is None:
        return True
    warnings.warn(
        f"rank {ranks.rank}: the process group is still referenced after destroy_process_group; its "
        f"{ranks.backend} threads run until the interpreter exits, which can abort the process at exit",
        RuntimeWarning,
        stacklevel=2,
    )
    return False


def check_batch_size(batch_size: int, ranks: Ranks) -> int:
    """Scenes per rank per step; the global batch must split evenly over the ranks."""
    if batch_size % ranks.world_size:
        raise ValueError(
            f"--batch-size {batch_size} (the global batch) does not split over {ranks.world_size} processes; "
            f"use a multiple of {ranks.world_size}, e.g. --batch-size {ranks.world_size * max(1, batch_size // ranks.world_size)}"
        )
    return batch_size // ranks.world_size


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int, ranks: Ranks) -> list[list[int]]:
    """This rank's share of every global batch of ``epoch`` (scene indices).

    The DistributedSampler's permutation for ``seed * 1000 + epoch`` equals the
    single-process order of ``run_epochs``. When ``n`` is not a multiple of the
    world size the sampler pads with the first indices of the order (each rank
    then takes the same number of steps, as DDP needs).
    """
    per_rank = check_batch_size(batch_size, ranks)
    sampler = DistributedSampler(
        range(n), num_replicas=ranks.world_size, rank=ranks.rank, shuffle=True, seed=seed * 1000, drop_last=False
    )
    sampler.set_epoch(epoch)
    return list(BatchSampler(sampler, per_rank, drop_last=False))


def steps_per_epoch(n: int, batch_size: int, ranks: Ranks) -> int:
    per_rank = check_batch_size(batch_size, ranks)
    return math.ceil(math.ceil(n / ranks.world_size) / per_rank)


def run_epochs_distributed(
    module,
    optimizer,
    ckpt: Path,
    state: dict,
    epochs: int,
    n: int,
    batch_size: int,
    seed: int,
    lr_at: Callable[[int], float],
    step: Callable[[list[int]], dict],
    ranks: Ranks,
    save: Callable[[Path, dict], None],
    progress=None,
) -> dict:
    """The epoch loop of :func:`~stamp_deploy.models.train.run_epochs` for one rank of a data-parallel fit (or the only process).

    ``step(indices)`` gets this rank's share of a global batch and returns the
    step's losses averaged over the ranks; the epoch means go into
    ``state["history"]`` and rank 0 alone writes the checkpoint (``save``),
    after which every rank waits for it, so a killed job resumes at the next
    epoch with any number of processes.
    """

    def save_then_wait(path: Path, st: dict) -> None:
        if ranks.is_main:
            save(path, st)
        ranks.barrier()

    return run_epochs(
        module,
        optimizer,
        ckpt,
        state,
        epochs,
        n,
        batch_size,
        seed,
        lr_at,
        step,
        progress,
        batches=lambda n_, b, s, epoch: epoch_batches(n_, b, s, epoch, ranks),
        save=save_then_wait,
    )
