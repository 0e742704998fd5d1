"""`stamp world ...`: generate, preview and measure the simulated world; OPV2V I/O."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Literal, Optional

import typer
from rich.console import Console
from rich.table import Table

from stamp_deploy.world import DEFAULT_HALF_EXTENT
from stamp_deploy.world.dataset import SPLIT_SIZES, default_dataset

from .errors import clean_errors
from .progress import progress_bar, split_scenes

app = typer.Typer(
    help="The simulated collaborative world (the embedded default data) and OPV2V folders.", no_args_is_help=True
)
console = Console()

RootOpt = typer.Option(None, "--root", help="Dataset root (default $STAMP_DATA or ~/.cache/stamp/world).")
SeedOpt = typer.Option(0, "--seed", help="Dataset seed: splits and every sample derive from it.")


def _spec(half_extent: float, cells: int = 128):
    from stamp_deploy.spec import FeatureSpec

    return FeatureSpec.square(1, cells, half_extent)


@app.command()
@clean_errors
def generate(
    root: Optional[Path] = RootOpt,
    seed: int = SeedOpt,
    train: int = typer.Option(SPLIT_SIZES["train"], help="Number of training samples."),
    val: int = typer.Option(SPLIT_SIZES["val"], help="Number of validation samples."),
    test: int = typer.Option(SPLIT_SIZES["test"], help="Number of test samples."),
    workers: int = typer.Option(2, help="Worker processes."),
) -> None:
    """Generate train/val/test splits as safetensors shards (resumes if interrupted)."""
    from stamp_deploy.world.dataset import generate_split
    from stamp_deploy.world.simulate import WorldConfig

    out = default_dataset(root, seed)
    t0 = time.perf_counter()
    total = train + val + test
    with progress_bar("simulating scenes", total) as advance:
        for split, n in (("train", train), ("val", val), ("test", test)):
            generate_split(out, split, n, WorldConfig(), seed=seed, workers=workers, progress=advance)
    dt = time.perf_counter() - t0
    console.print(
        f"dataset: [bold]{out}[/]  ({total} samples in {dt:.1f} s, {dt / max(total, 1) * 1000:.0f} ms/sample)"
    )


@app.command()
@clean_errors
def preview(
    out: Path = typer.Option(Path("preview.png"), "--out", help="PNG to write."),
    seed: int = typer.Option(7, "--scene-seed", help="Seed of a freshly simulated scene (when no --split is given)."),
    split: Optional[str] = typer.Option(None, help="Draw a sample of a generated split instead."),
    index: int = typer.Option(0, help="Sample index in --split."),
    root: Optional[Path] = RootOpt,
    dataset_seed: int = typer.Option(0, "--seed", help="Dataset seed for --split."),
    extent: float = typer.Option(
        DEFAULT_HALF_EXTENT, help="Half size (m) of the label extent drawn around each agent."
    ),
) -> None:
    """Draw one scene: BEV map, boxes, agents, LiDAR, label rasters and camera images."""
    from stamp_deploy.world.preview import draw_scene, save_figure

    if split is None:
        from stamp_deploy.world.simulate import simulate_scene

        scene = simulate_scene(seed)
    else:
        if index < 0:
            raise ValueError(f"--index must be >= 0, got {index}")
        scene = split_scenes(split, index + 1, root=root, seed=dataset_seed)[index]
    path = save_figure(draw_scene(scene, _spec(extent)), out)
    console.print(f"wrote {path} (scene {scene.scene_id}: {scene.num_agents} CAVs, {len(scene.vehicles)} vehicles)")


@app.command()
@clean_errors
def sequences(
    split: str = typer.Option("test", help="Split whose sequences to generate (sequence i starts from its scene i)."),
    count: int = typer.Option(10, "--count", help="Number of sequences."),
    workers: int = typer.Option(2, help="Worker processes."),
    root: Optional[Path] = RootOpt,
    seed: int = SeedOpt,
    json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the generation times as JSON."),
) -> None:
    """Generate 10 Hz sequences of a split as safetensors shards (resumes if interrupted) and time them."""
    from stamp_deploy.world.dataset import DatasetError, SequenceShards, generate_sequences
    from stamp_deploy.world.simulate import WorldConfig

    if count < 1:
        raise ValueError(f"--count must be >= 1, got {count}")
    out = default_dataset(root, seed)
    try:
        held = len(SequenceShards(out, split))
    except DatasetError:
        held = 0
    t0 = time.perf_counter()
    with progress_bar(f"simulating {split} sequences", count) as advance:
        generate_sequences(out, split, count, WorldConfig(), seed=seed, workers=workers, progress=advance)
    dt = time.perf_counter() - t0
    seqs = SequenceShards(out, split)
    made = range(min(held, count), count)  # the ones this run simulated (the split held the first `held`)
    captures = sum(len(seqs.meta(i)["agent_ids"]) for i in made) * seqs.frames
    result = {
        "split": split,
        "sequences": count,
        "frames": seqs.frames,
        "workers": workers,
        "simulated_sequences": len(made),
        "simulated_captures": captures,
        "wall_s": dt,
        "ms_per_sequence": dt / len(made) * 1000 if made else None,
        "ms_per_capture": dt / captures * 1000 if captures else None,
    }
    console.print(f"sequences: [bold]{seqs.dir}[/] ({len(seqs)} held)")
    if made:
        console.print(
            f"simulated {len(made)} sequences, {captures} CAV captures in {dt:.1f} s with {workers} workers: "
            f"{result['ms_per_sequence']:.0f} ms per sequence, {result['ms_per_capture']:.1f} ms per capture"
        )
    else:
        console.print(f"all {count} sequences were there already (nothing simulated)")
    if json_out:
        json_out.write_text(json.dumps(result, indent=2))


def _frame_list(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--frames must be comma-separated frame numbers, got {text!r}") from None


@app.command("preview-sequence")
@clean_errors
def preview_sequence(
    out: Path = typer.Option(Path("sequence.png"), "--out", help="PNG to write."),
    seed: int = typer.Option(
        7, "--scene-seed", help="Seed of a freshly simulated sequence (when no --split is given)."
    ),
    split: Optional[str] = typer.Option(None, help="Draw a sequence of a generated split instead."),
    index: int = typer.Option(0, help="Sequence index in --split."),
    frames: str = typer.Option("0,2,4,6", help="Comma-separated frames to draw side by side."),
    root: Optional[Path] = RootOpt,
    dataset_seed: int = typer.Option(0, "--seed", help="Dataset seed for --split."),
    extent: float = typer.Option(
        DEFAULT_HALF_EXTENT, help="Half size (m) of the label extent drawn around each agent."
    ),
) -> None:
    """Draw one sequence: the BEV map at a few frames side by side, with motion, over the ego's front camera."""
    from stamp_deploy.world.preview import draw_sequence, save_figure

    picks = _frame_list(frames)
    if split is None:
        from stamp_deploy.world.sequence import simulate_sequence

        seq = simulate_sequence(seed)
    else:
        from stamp_deploy.world.dataset import first_sequences

        if index < 0:
            raise ValueError(f"--index must be >= 0, got {index}")
        with progress_bar(f"sequences of the {split} split", index + 1) as advance:
            seq = first_sequences(split, index + 1, root=root, seed=dataset_seed, progress=advance)[index]
    path = save_figure(draw_sequence(seq, picks, _spec(extent)), out)
    moving = int((abs(seq.velocity).sum(axis=1) > 0).sum())
    console.print(
        f"wrote {path} (sequence {seq.scene_id}: {seq.num_agents} CAVs, {len(seq.start)} vehicles, {moving} moving)"
    )


@app.command()
@clean_errors
def stats(
    split: str = typer.Option("test", help="Split to measure."),
    root: Optional[Path] = RootOpt,
    seed: int = SeedOpt,
    extent: float = typer.Option(DEFAULT_HALF_EXTENT, help="Half size (m) of each agent's extent."),
    min_points: int = typer.Option(1, help="A vehicle counts as seen with at least this many LiDAR points on it."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the numbers as JSON."),
) -> None:
    """Does collaboration matter? Vehicles seen by the ego's own LiDAR vs. by any agent's."""
    from stamp_deploy.world.stats import coverage

    scenes = split_scenes(split, None, root=root, seed=seed)
    with progress_bar(f"measuring {split}", len(scenes)) as advance:
        result = coverage(scenes, _spec(extent), min_points=min_points, progress=advance)
    result["split"] = split
    table = Table(title=f"visibility on {split} ({result['frames']} frames, {result['ego_views']} ego views)")
    for col in ("GT vehicles in extent", "seen by own LiDAR", "seen by any agent", "own fraction", "union fraction"):
        table.add_column(col, justify="right")
    table.add_row(
        str(result["gt_vehicles_in_extent"]),
        str(result["seen_by_own_lidar"]),
        str(result["seen_by_any_agent_lidar"]),
        f"{result['own_fraction']:.3f}",
        f"{result['union_fraction']:.3f}",
    )
    console.print(table)
    if json_out:
        json_out.write_text(json.dumps(result, indent=2))


@app.command("to-opv2v")
@clean_errors
def to_opv2v(
    out: Path = typer.Option(..., "--out", help="Folder to write the OPV2V layout into."),
    split: str = typer.Option("test", help="Split to export."),
    limit: int = typer.Option(10, help="Number of samples."),
    root: Optional[Path] = RootOpt,
    seed: int = SeedOpt,
) -> None:
    """Write simulated scenes in the OPV2V layout (yaml + binary .pcd + camera PNGs)."""
    from stamp_deploy.world.opv2v import write_scene

    if limit < 1:
        raise ValueError(f"--limit must be >= 1, got {limit}")
    scenes = split_scenes(split, limit, root=root, seed=seed)
    n = len(scenes)
    with progress_bar("writing OPV2V", n) as advance:
        for i in range(n):
            write_scene(scenes[i], out, split)
            advance()
    console.print(f"wrote {n} scenes to {out / split}")


@app.command("read-opv2v")
@clean_errors
def read_opv2v(
    root: Path = typer.Argument(..., help="OPV2V root folder (containing split folders)."),
    split: str = typer.Option("test", help="Split folder to read."),
    extent: float = typer.Option(
        DEFAULT_HALF_EXTENT, help="Half size (m) of each agent's extent for the visibility numbers."
    ),
    center_convention: Literal["opencood", "rotated"] = typer.Option(
        "opencood",
        "--center-convention",
        help="Box centre of a vehicle entry: location + center (opencood, the field's loaders) "
        "or location + R(angle) @ center (rotated); see docs/formats/opv2v.md.",
    ),
) -> None:
    """Read every frame of an OPV2V folder, check it, and summarise it."""
    from stamp_deploy.world.opv2v import OPV2VDataset
    from stamp_deploy.world.stats import coverage

    ds = OPV2VDataset(root, split, center_convention=center_convention)
    with progress_bar(f"reading {root / split}", len(ds)) as advance:
        result = coverage((ds[i] for i in range(len(ds))), _spec(extent), progress=advance)
    console.print(
        f"{result['frames']} frames, {result['ego_views']} agent views, {result['mean_points_per_sweep']:.0f} points per sweep; "
        f"vehicles in extent seen by own LiDAR {result['own_fraction']:.3f}, by any agent {result['union_fraction']:.3f}"
    )
