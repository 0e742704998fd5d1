"""The paper's visualisation: fused feature maps and outputs before/after alignment."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from ..geometry.boxes import bev_corners  # noqa: E402
from ..models.agent import FeatureBatch  # noqa: E402
from ..world.labels import bev_dynamic, bev_static, visible_boxes  # noqa: E402
from ..world.loader import collate_scenes  # noqa: E402
from .hetero import SETTINGS, HeteroSetting, assemble, assign_types  # noqa: E402

__all__ = ["alignment_figure", "axis_figure"]


def _norm_map(f: torch.Tensor) -> np.ndarray:
    m = f.norm(dim=0).numpy()
    return m / (m.max() + 1e-9)


def _extent(spec):
    return (spec.y_max, spec.y_min, spec.x_min, spec.x_max)  # forward up, left on the left


def _short(name: str) -> str:
    """``agent1`` for ``agent1-lidar-voxel-attn-det``; a user's ``pkg.mod:factory`` keeps its factory name."""
    return name.rsplit(":", 1)[-1].split("-")[0]


def _bare(ax) -> None:
    ax.set_xticks([])
    ax.set_yticks([])


def _draw_boxes(ax, spec, gt, pred=None) -> None:
    ax.set_facecolor("#111")
    for boxes, colour, lw in ((gt, "#33dd33", 1.4), (pred, "#ff4040", 0.9)):
        if boxes is None or not len(boxes):
            continue
        for c in bev_corners(np.asarray(boxes).reshape(-1, 7)):
            ax.plot(np.r_[c[:, 1], c[0, 1]], np.r_[c[:, 0], c[0, 0]], color=colour, lw=lw)
    e = _extent(spec)
    ax.set_xlim(e[0], e[1])
    ax.set_ylim(e[2], e[3])
    ax.set_aspect("equal")
    _bare(ax)


def _draw_labels(ax, spec, labels, vmax) -> None:
    ax.imshow(labels[::-1, ::-1], extent=_extent(spec), cmap="viridis", vmin=0, vmax=vmax, interpolation="nearest")
    _bare(ax)


def _show(ax, model, scene, out=None) -> None:
    """Ground truth (out is None) or the model's output for the scene's ego."""
    spec = model.feature_spec
    if model.task == "detection":
        gt, _ = visible_boxes(scene, 0, spec)
        _draw_boxes(ax, spec, gt, None if out is None else model.predict(out)[0][0])
        return
    vmax = 2 if model.task == "static_seg" else 1
    if out is None:
        lab = bev_static(scene, 0, spec) if model.task == "static_seg" else bev_dynamic(scene, 0, spec)
    else:
        lab = model.predict(out)[0]
    _draw_labels(ax, spec, lab, vmax)


@torch.no_grad()
def alignment_figure(setting: HeteroSetting, scene, scene_index: int = 0):
    """One row per agent as ego: ground truth, outputs and fused feature norms for
    non-collab / collab w/o CFA / STAMP (green: ground truth boxes, red: predictions)."""
    names = list(setting.agents)
    batch = collate_scenes([scene])
    feats = {n: setting.agents[n].encode(batch) for n in names}
    fig, axes = plt.subplots(len(names), 6, figsize=(18, 3.1 * len(names)), squeeze=False)
    titles = [
        "ground truth",
        "non-collab output",
        "w/o CFA output",
        "STAMP output",
        "fused feature w/o CFA",
        "fused feature STAMP",
    ]
    for r, ego in enumerate(names):
        model = setting.agents[ego]
        spec = model.feature_spec
        types = assign_types(names, ego, scene.num_agents, scene_index)
        poses = batch.lidar_pose.numpy()
        outs, fused = [], []
        for mode in SETTINGS:
            x, keep = assemble(setting, feats, ego, types, mode)
            f = model.fuse(x, FeatureBatch.of_agents(batch, keep), poses[keep])
            fused.append(f)
            outs.append(model.decode(f))
        fused_raw, fused_stamp = fused[1], fused[2]
        _show(axes[r, 0], model, scene)
        axes[r, 0].set_ylabel(
            f"{_short(ego)} ({model.task})\nneighbours: {', '.join(_short(t) for t in types[1:])}", fontsize=8
        )
        for c, out in enumerate(outs, start=1):
            _show(axes[r, c], model, scene, out)
        for c, fused in ((4, fused_raw), (5, fused_stamp)):
            axes[r, c].imshow(_norm_map(fused[0])[::-1, ::-1], extent=_extent(spec), cmap="magma")
            _bare(axes[r, c])
    for c, t in enumerate(titles):
        axes[0, c].set_title(t, fontsize=10)
    fig.suptitle(
        f"scene {scene.scene_id}: {scene.num_agents} CAVs; each row one agent as ego (forward up); "
        "boxes: green ground truth, red predictions; feature maps: channel norm",
        fontsize=11,
    )
    fig.tight_layout()
    return fig


def axis_figure(result: dict, main_metrics: dict[str, str]):
    """Each ego's main metric against the result's axis (pose noise σ, or latency in ms), one line per row."""
    keys = [k for k in result if k != "age_ms"]
    axis, values = keys[0].split("=", 1)[0], [float(k.split("=", 1)[1]) for k in keys]
    egos = list(main_metrics)
    fig, axes = plt.subplots(1, len(egos), figsize=(4.2 * len(egos), 3.6), squeeze=False)
    for ax, ego in zip(axes[0], egos):
        for row in result[keys[0]]:
            ys = [result[k][row][ego][main_metrics[ego]] for k in keys]
            style = "--" if row == "non-collab" else ":" if "onnxruntime" in row else "-"
            ax.plot(values, ys, style, marker="x" if "onnxruntime" in row else "o", ms=4, label=row)
        ax.set_title(f"{_short(ego)} ({main_metrics[ego]})", fontsize=9)
        ax.set_xlabel("latency (ms)" if axis == "latency" else "pose noise σ (m, °)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("main metric")
    axes[0][-1].legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    return fig
