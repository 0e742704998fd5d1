"""A PNG of one scene: BEV map with roads, lanes, buildings, boxes, agents and
their LiDAR points, the ego's BEV label rasters, and every camera image; and of
one sequence: the BEV map at a few frames side by side over the ego's front camera."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon as MplPolygon  # noqa: E402

from ..atomic import atomic_path  # noqa: E402
from ..spec import FeatureSpec  # noqa: E402
from .labels import bev_dynamic, bev_static  # noqa: E402
from .sample import CAMERA_NAMES, Scene  # noqa: E402
from .sequence import SceneSequence  # noqa: E402

__all__ = ["draw_scene", "draw_sequence", "save_figure"]

AGENT_COLOURS = ("#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e")


def _corners(x, y, l, w, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array([[l / 2, w / 2], [-l / 2, w / 2], [-l / 2, -w / 2], [l / 2, -w / 2]])
    return local @ np.array([[c, s], [-s, c]]) + (x, y)


def save_figure(fig, out: str | Path, dpi: int = 110) -> Path:
    """Write a figure atomically (temp file in the target folder, then rename)."""
    out = Path(out)
    try:
        with atomic_path(out) as tmp:
            fig.savefig(tmp, dpi=dpi, bbox_inches="tight")
    finally:
        plt.close(fig)
    return out


def _draw_map(ax, scene: Scene) -> None:
    """Roads, lane markings and buildings (world frame)."""
    for cx, cy, length, width, yaw in scene.road_map.roads:
        ax.add_patch(MplPolygon(_corners(cx, cy, length, width, yaw), closed=True, fc="#4a4a50", ec="none", zorder=1))
    for x0, y0, x1, y1 in scene.road_map.lanes:
        ax.plot([x0, x1], [y0, y1], color="#f2f2e6", lw=0.8, zorder=2)
    for x, y, _z, l, w, _h, yaw in scene.road_map.buildings:
        ax.add_patch(MplPolygon(_corners(x, y, l, w, yaw), closed=True, fc="#a08b76", ec="#5a4a3a", lw=0.6, zorder=3))


def _draw_lidar_and_vehicles(ax, scene: Scene) -> None:
    """Every agent's LiDAR points above the ground, then the vehicle boxes (agents in their colour)."""
    agent_ids = {a.agent_id: k for k, a in enumerate(scene.agents)}
    for k, a in enumerate(scene.agents):
        pts = a.lidar
        m = a.to_world
        world = pts[:, :3] @ m[:3, :3].T + m[:3, 3]
        sel = world[:, 2] > 0.15  # skip ground returns to keep the map readable
        ax.scatter(world[sel, 0], world[sel, 1], s=0.3, c=AGENT_COLOURS[k % 5], alpha=0.6, zorder=4, linewidths=0)
    for box, vid in zip(scene.vehicles, scene.vehicle_ids):
        x, y, _z, l, w, _h, yaw = box
        is_agent = int(vid) in agent_ids
        colour = AGENT_COLOURS[agent_ids[int(vid)] % 5] if is_agent else "#ffd21f"
        ax.add_patch(
            MplPolygon(
                _corners(x, y, l, w, yaw),
                closed=True,
                fc=colour if is_agent else "none",
                ec="k" if is_agent else colour,
                lw=1.2,
                zorder=5,
            )
        )
        ax.plot([x, x + 0.5 * l * np.cos(yaw)], [y, y + 0.5 * l * np.sin(yaw)], color="k", lw=0.8, zorder=6)


def _draw_agent_ranges(ax, scene: Scene, spec: FeatureSpec) -> None:
    """Each agent's BEV range (dashed) and its name."""
    for k, a in enumerate(scene.agents):
        x, y, yaw = a.lidar_pose[0], a.lidar_pose[1], np.radians(a.lidar_pose[4])
        ext = _corners(
            x + (spec.x_min + spec.x_max) / 2 * np.cos(yaw) - (spec.y_min + spec.y_max) / 2 * np.sin(yaw),
            y + (spec.x_min + spec.x_max) / 2 * np.sin(yaw) + (spec.y_min + spec.y_max) / 2 * np.cos(yaw),
            spec.x_max - spec.x_min,
            spec.y_max - spec.y_min,
            yaw,
        )
        ax.add_patch(MplPolygon(ext, closed=True, fc="none", ec=AGENT_COLOURS[k % 5], ls="--", lw=1.0, zorder=6))
        ax.annotate(
            f"CAV {a.agent_id}" + (" (ego)" if k == 0 else ""),
            (x, y),
            xytext=(4, 4),
            textcoords="offset points",
            color="white",
            fontsize=8,
            weight="bold",
            zorder=7,
        )


def _draw_bev(ax, scene: Scene, spec: FeatureSpec) -> None:
    """The world-frame BEV map around the ego."""
    ax.set_facecolor("#7d9a66")
    ego_xy = scene.agents[0].lidar_pose[:2]
    span = 60.0
    _draw_map(ax, scene)
    _draw_lidar_and_vehicles(ax, scene)
    _draw_agent_ranges(ax, scene, spec)
    ax.set_xlim(ego_xy[0] - span, ego_xy[0] + span)
    ax.set_ylim(ego_xy[1] - span, ego_xy[1] + span)
    ax.set_aspect("equal")
    ax.set_title(
        f"scene {scene.scene_id}: {scene.num_agents} CAVs, {len(scene.vehicles)} vehicles, "
        f"{len(scene.road_map.buildings)} buildings/walls (world frame, m)",
        fontsize=10,
    )


def _draw_ego_labels(axl, scene: Scene, spec: FeatureSpec) -> None:
    """The ego's label rasters (row = x forward, drawn with forward up)."""
    st = bev_static(scene, 0, spec)
    dy = bev_dynamic(scene, 0, spec)
    lab = np.zeros(st.shape + (3,))
    lab[st == 1] = (0.35, 0.35, 0.38)
    lab[st == 2] = (0.95, 0.95, 0.9)
    lab[dy == 1] = (1.0, 0.82, 0.1)
    axl.imshow(lab[::-1, ::-1], extent=(spec.y_max, spec.y_min, spec.x_min, spec.x_max))
    axl.set_title("ego labels: road / lane / vehicle\n(ego frame, forward up)", fontsize=9)
    axl.set_xlabel("y (m, left)")
    axl.set_ylabel("x (m, forward)")


def _draw_ego_lidar(axp, scene: Scene, spec: FeatureSpec) -> None:
    """The ego's LiDAR points inside its BEV range, coloured by height."""
    pts = scene.agents[0].lidar
    inside = (pts[:, 0] > spec.x_min) & (pts[:, 0] < spec.x_max) & (pts[:, 1] > spec.y_min) & (pts[:, 1] < spec.y_max)
    axp.scatter(pts[inside, 1], pts[inside, 0], s=0.2, c=pts[inside, 2], cmap="viridis", linewidths=0)
    axp.set_xlim(spec.y_max, spec.y_min)
    axp.set_ylim(spec.x_min, spec.x_max)
    axp.set_aspect("equal")
    axp.set_title(f"ego LiDAR ({len(pts)} points, colour = z)", fontsize=9)


def _draw_cameras(fig, grid, scene: Scene, n_cam_rows: int) -> None:
    """The four camera images of the first ``n_cam_rows`` agents (ego first)."""
    for row in range(n_cam_rows):
        a = scene.agents[row]
        for c in range(4):
            if n_cam_rows == 1:
                axc = fig.add_subplot(grid[1, 2 + c])
            else:
                sub = grid[1, 2 + c].subgridspec(n_cam_rows, 1)
                axc = fig.add_subplot(sub[row, 0])
            axc.imshow(a.camera_images[c])
            axc.set_axis_off()
            axc.set_title(f"CAV {a.agent_id} {CAMERA_NAMES[c]}", fontsize=7)


def draw_scene(scene: Scene, spec: FeatureSpec, max_camera_agents: int = 2):
    """Figure of a scene (matplotlib Figure)."""
    n_cam_rows = min(max_camera_agents, scene.num_agents)
    fig = plt.figure(figsize=(17, 9.5))
    grid = fig.add_gridspec(max(2, n_cam_rows * 1), 6, width_ratios=[3.2, 3.2, 1.6, 1.6, 1.6, 1.6])
    _draw_bev(fig.add_subplot(grid[:, :2]), scene, spec)
    _draw_ego_labels(fig.add_subplot(grid[0, 2:4]), scene, spec)
    _draw_ego_lidar(fig.add_subplot(grid[0, 4:6]), scene, spec)
    _draw_cameras(fig, grid, scene, n_cam_rows)  # ego and one neighbour
    fig.tight_layout()
    return fig


def _draw_motion(ax, seq: SceneSequence, t: float, earlier: list[float]) -> None:
    """Each moving vehicle's velocity arrow at time ``t`` and its faint outlines at the ``earlier`` times."""
    moving = np.nonzero(np.hypot(seq.velocity[:, 0], seq.velocity[:, 1]) > 0)[0]
    for te in earlier:
        for x, y, _z, l, w, _h, yaw in seq.boxes_at(te)[moving]:
            ax.add_patch(
                MplPolygon(_corners(x, y, l, w, yaw), closed=True, fc="none", ec="w", lw=0.6, alpha=0.35, zorder=4)
            )
    if len(moving):
        now = seq.boxes_at(t)[moving]
        v = seq.velocity[moving]
        ax.quiver(
            now[:, 0],
            now[:, 1],
            v[:, 0],
            v[:, 1],
            color="w",
            angles="xy",
            scale_units="xy",
            scale=1.0,
            width=0.004,
            zorder=8,
        )


def draw_sequence(seq: SceneSequence, frames: list[int], spec: FeatureSpec):
    """Figure of a sequence (matplotlib Figure): for each of ``frames``, the BEV map with every vehicle at
    the ego's capture time of that frame (moving ones with their velocity arrow over 1 s and faint outlines
    at the ego's earlier capture times), the CAVs' LiDAR points of that frame and each CAV's capture time;
    under each, the ego's front camera image of that frame."""
    if not frames:
        raise ValueError("draw_sequence needs at least one frame")
    if any(not 0 <= n < seq.num_frames for n in frames):
        raise ValueError(f"frames {frames} outside the sequence's {seq.num_frames} frames")
    times = seq.times
    fig = plt.figure(figsize=(5.2 * len(frames), 7.6))
    grid = fig.add_gridspec(2, len(frames), height_ratios=[5.0, 1.6])
    for col, n in enumerate(frames):
        scene = seq.scene([n] * seq.num_agents)
        ax = fig.add_subplot(grid[0, col])
        _draw_bev(ax, scene, spec)
        _draw_motion(ax, seq, times[n, 0], [float(times[m, 0]) for m in range(n)])
        clocks = ", ".join(f"{a.agent_id}: {times[n, k] * 1000:.0f}" for k, a in enumerate(scene.agents))
        ax.set_title(
            f"sequence {seq.scene_id}, frame {n}: ego t = {times[n, 0] * 1000:.0f} ms\nCAV captures (ms) {clocks}",
            fontsize=8,
        )
        axc = fig.add_subplot(grid[1, col])
        axc.imshow(seq.frames[n][0].camera_images[0])
        axc.set_axis_off()
        axc.set_title(f"ego CAV {scene.agents[0].agent_id} {CAMERA_NAMES[0]}, frame {n}", fontsize=8)
    fig.tight_layout()
    return fig
