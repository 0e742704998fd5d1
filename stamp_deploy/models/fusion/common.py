"""Shared plumbing of the fusion layers: grouping agents by scene and masking.

Every fusion layer receives ``x`` of shape ``(A, C, H, W)``: the agents of
scene 0, then those of scene 1, ..., each scene's ego first, all already
warped into their scene's ego frame, and ``record_len`` ``(B,)`` with the
number of agents per scene (sum = A). Cells that a neighbour does not cover
after warping (zero padding of ``grid_sample``) and agents dropped by the
caller (e.g. beyond the communication range, zeroed) are all-zero feature
vectors; the layers treat them as *absent* rather than as a zero observation,
so they never dilute the ego.

``record_len=None`` means ``x`` is one scene (ego first). That form has no
data-dependent control flow, so a fusion layer called with it exports to ONNX
with a dynamic number of agents.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["as_record_len", "downsample_mask", "ego_indices", "group_by_scene", "masked_softmax", "nonzero_mask"]


def as_record_len(record_len, num_agents: int) -> torch.Tensor:
    """Validated int64 ``(B,)`` tensor of agents per scene; raises ValueError on mismatch."""
    rl = torch.as_tensor(record_len, dtype=torch.long).reshape(-1).cpu()
    if rl.numel() == 0:
        raise ValueError("record_len must name at least one scene")
    if bool((rl < 1).any()):
        raise ValueError(f"record_len entries must be >= 1 (each scene has its ego); got {rl.tolist()}")
    if int(rl.sum()) != int(num_agents):
        raise ValueError(f"record_len sums to {int(rl.sum())} but x holds {num_agents} agents")
    return rl


def ego_indices(record_len, num_agents: int) -> torch.Tensor:
    """``(B,)`` int64 row of each scene's ego in the stacked ``(A, ...)`` tensor."""
    if record_len is None:
        return torch.zeros(1, dtype=torch.long)
    rl = as_record_len(record_len, num_agents)
    return torch.cumsum(rl, 0) - rl


def group_by_scene(x: torch.Tensor, record_len) -> tuple[torch.Tensor, torch.Tensor]:
    """Pad ``(A, ...)`` agents into ``(B, L, ...)`` with ``L = max(record_len)``.

    Returns ``(grouped, present)`` where ``present`` is a ``(B, L)`` bool mask of
    the real agents; padded slots hold zeros. Slot 0 of every scene is its ego.
    With ``record_len=None`` ``x`` is one scene: ``(x[None], all True)``.
    """
    if record_len is None:
        return x[None], torch.ones((1, x.shape[0]), dtype=torch.bool, device=x.device)
    rl = as_record_len(record_len, x.shape[0])
    b, l = rl.numel(), int(rl.max())
    starts = torch.cumsum(rl, 0) - rl
    slot = torch.arange(l)
    present = slot[None, :] < rl[:, None]
    index = torch.where(present, starts[:, None] + slot[None, :], torch.zeros_like(starts)[:, None])
    grouped = x[index.reshape(-1).to(x.device)].reshape(b, l, *x.shape[1:])
    present = present.to(x.device)
    shape = (b, l) + (1,) * (x.dim() - 1)
    grouped = grouped * present.reshape(shape).to(x.dtype)
    return grouped, present


def nonzero_mask(x: torch.Tensor) -> torch.Tensor:
    """``(N, 1, H, W)`` bool: the feature vector at the location is not all-zero."""
    return (x != 0).any(dim=1, keepdim=True)


def downsample_mask(mask: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Resize a ``(N, 1, H, W)`` bool mask: a coarse cell is valid if any fine cell is."""
    if tuple(mask.shape[-2:]) == tuple(size):
        return mask
    m = mask.to(torch.float32)
    if mask.shape[-2] >= size[0] and mask.shape[-1] >= size[1]:
        m = F.adaptive_max_pool2d(m, size)
    else:
        m = F.interpolate(m, size=size, mode="nearest")
    return m > 0


def masked_softmax(scores: torch.Tensor, valid: torch.Tensor, dim: int) -> torch.Tensor:
    """Softmax over ``dim`` restricted to ``valid`` entries; all-invalid slices give all-zero weights.

    Invalid entries are filled with a large finite negative value rather than
    ``-inf``, so neither the forward nor the backward pass produces NaN.
    """
    neg = torch.finfo(scores.dtype).min / 2
    w = torch.softmax(scores.masked_fill(~valid, neg), dim=dim)
    return w * valid.to(w.dtype)
