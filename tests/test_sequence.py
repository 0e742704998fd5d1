"""10 Hz sequences of the simulated world: motion, capture clocks, storage, CLI; snapshots unchanged."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from stamp_deploy.world.dataset import (
    DatasetError,
    SequenceShards,
    first_sequences,
    generate_sequences,
    generate_split,
    sample_seed,
)
from stamp_deploy.world.raycast import on_road
from stamp_deploy.world.sequence import PERIOD_S, SEQUENCE_FRAMES, SPEED_MAX, SPEED_MIN, simulate_sequence
from stamp_deploy.world.simulate import lidar_pose_of, simulate_scene

ROOT = Path(__file__).resolve().parents[1]

# sha256 of simulate_scene(sample_seed(0, "test", i), small_world) (see _scene_sha), recorded before sequences
# existed: the snapshot splits must stay bit for bit what every measured number was made on.
SNAPSHOT_SHA = {
    0: "a47df1123cd28a2e181748872a3415b9ea111380a44b64b2b45105b1e89eee4f",
    1: "6e63815cb526f87bdc86e40fe90bb4d09ea3f8058ebcad5aa892e5c3a466f46d",
    2: "ffca97ea5f7e15cc30eaab4b2f6c4a320bec137dbd9c92628a72fdf6bbb487a5",
}


def _scene_sha(s) -> str:
    h = hashlib.sha256()
    arrays = [s.vehicles, s.vehicle_ids, s.road_map.roads, s.road_map.lanes, s.road_map.buildings]
    arrays.append(np.array([s.scene_id, s.timestamp]))
    for a in s.agents:
        arrays += [np.array([a.agent_id]), a.lidar_pose, a.lidar, a.camera_images, a.camera_intrinsics]
        arrays += [a.camera_extrinsics, a.lidar_hits]
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _same_sequence(a, b) -> None:
    assert a.scene_id == b.scene_id and a.agents == b.agents
    for name in ("vehicle_ids", "start", "velocity", "phases"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_array_equal(a.road_map.buildings, b.road_map.buildings)
    assert a.num_frames == b.num_frames
    for row_a, row_b in zip(a.frames, b.frames):
        for fa, fb in zip(row_a, row_b):
            assert fa.agent_id == fb.agent_id
            for name in ("lidar_pose", "lidar", "camera_images", "lidar_hits"):
                np.testing.assert_array_equal(getattr(fa, name), getattr(fb, name))


@pytest.fixture(scope="module")
def sequences(small_world):
    """The first three test sequences of dataset seed 0 (the small world)."""
    return [simulate_sequence(sample_seed(0, "test", i), small_world) for i in range(3)]


def test_snapshot_scenes_unchanged(small_world):
    for i, sha in SNAPSHOT_SHA.items():
        assert _scene_sha(simulate_scene(sample_seed(0, "test", i), small_world)) == sha


def test_same_seed_same_sequence(sequences, small_world):
    _same_sequence(sequences[0], simulate_sequence(sample_seed(0, "test", 0), small_world))
    assert sequences[0].num_frames == SEQUENCE_FRAMES


def test_start_is_the_snapshot(sequences, small_world):
    for i, seq in enumerate(sequences):
        scene = simulate_scene(sample_seed(0, "test", i), small_world)
        np.testing.assert_array_equal(seq.start, scene.vehicles)
        np.testing.assert_array_equal(seq.boxes_at(0.0), scene.vehicles)
        np.testing.assert_array_equal(seq.vehicle_ids, scene.vehicle_ids)
        assert [int(seq.vehicle_ids[a]) for a in seq.agents] == [a.agent_id for a in scene.agents]
        assert seq.scene_id == scene.scene_id
        np.testing.assert_array_equal(seq.road_map.roads, scene.road_map.roads)


def test_motion_along_roads(sequences):
    moved = 0
    for seq in sequences:
        speed = np.hypot(seq.velocity[:, 0], seq.velocity[:, 1])
        parked = ~on_road(seq.start[:, :2], seq.road_map.roads)
        assert np.all(speed[parked] == 0)
        moving = speed > 0
        moved += int(moving.sum())
        assert np.all((speed[moving] >= SPEED_MIN) & (speed[moving] <= SPEED_MAX))
        road_yaws = np.unique(np.round(np.mod(seq.road_map.roads[:, 4], np.pi / 2), 9))
        assert len(road_yaws) == 1  # roads run at rotation or rotation + pi/2
        direction = np.arctan2(seq.velocity[moving, 1], seq.velocity[moving, 0])
        off_axis = np.mod(direction - road_yaws[0] + np.pi / 4, np.pi / 2) - np.pi / 4
        np.testing.assert_allclose(off_axis, 0.0, atol=1e-9)
        heading = np.stack([np.cos(seq.start[moving, 6]), np.sin(seq.start[moving, 6])], axis=1)
        assert np.all((heading * seq.velocity[moving]).sum(axis=1) > 0)  # the way it faces
        # z, size and yaw never change; x, y advance linearly
        later = seq.boxes_at(0.45)
        np.testing.assert_array_equal(later[:, 2:], seq.start[:, 2:])
        np.testing.assert_allclose(later[:, :2], seq.start[:, :2] + 0.45 * seq.velocity)
    assert moved >= 5  # the traffic does drive


def test_no_footprints_overlap(sequences):
    for seq in sequences:
        radius = 0.5 * np.hypot(seq.start[:, 3], seq.start[:, 4])
        reach = radius[:, None] + radius[None, :]
        off_diagonal = ~np.eye(len(radius), dtype=bool)
        for t in seq.times.ravel():
            xy = seq.boxes_at(t)[:, :2]
            d = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1))
            assert np.all(d[off_diagonal] >= reach[off_diagonal])


def test_capture_clocks_and_poses(sequences, small_world):
    for seq in sequences:
        assert seq.phases[0] == 0.0
        assert np.all((seq.phases >= 0) & (seq.phases < PERIOD_S))
        times = seq.times
        assert times.shape == (seq.num_frames, seq.num_agents)
        np.testing.assert_allclose(np.diff(times, axis=0), PERIOD_S)
        for n in range(seq.num_frames):
            for k, a in enumerate(seq.agents):
                frame = seq.frames[n][k]
                assert frame.agent_id == int(seq.vehicle_ids[a])
                np.testing.assert_array_equal(
                    frame.lidar_pose, lidar_pose_of(seq.boxes_at(times[n, k])[a], small_world.lidar)
                )
                assert len(frame.lidar_hits) == len(seq.start)
    assert len({float(p) for seq in sequences for p in seq.phases[1:]}) > 1  # drawn, not all alike


def test_scene_of_picks(sequences):
    seq = sequences[0]
    picks = [3] + [2] * (seq.num_agents - 1)
    scene = seq.scene(picks)
    t = seq.times[3, 0]
    np.testing.assert_array_equal(scene.vehicles, seq.boxes_at(t))
    assert scene.timestamp == round(t * 1000) == 300
    assert scene.scene_id == seq.scene_id
    assert all(a is seq.frames[p][k] for a, k, p in zip(scene.agents, range(seq.num_agents), picks))
    assert seq.scene(picks, at=0.25).timestamp == 250
    with pytest.raises(ValueError):
        seq.scene([0])
    with pytest.raises(IndexError):
        seq.scene([seq.num_frames] * seq.num_agents)


def _shard_shas(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.glob("*.safetensors"))}


def test_storage_resumes(tmp_path, small_world):
    data = tmp_path / "data"
    folder = generate_sequences(data, "test", 3, small_world, seed=0, shard_size=2, frames=3)
    assert folder == data / "sequences" / "test"
    shas = _shard_shas(folder)
    assert len(shas) == 2
    index = json.loads((folder / "index.json").read_text())
    assert index["frames"] == 3 and index["period_s"] == PERIOD_S and index["num_samples"] == 3
    stored = SequenceShards(data, "test")
    assert len(stored) == 3
    _same_sequence(stored[2], simulate_sequence(sample_seed(0, "test", 2), small_world, frames=3))
    assert stored.meta(0)["phases"] == [float(p) for p in stored[0].phases]

    (folder / "shard-00001.safetensors").unlink()  # an interrupted run
    seen = []
    generate_sequences(data, "test", 3, small_world, seed=0, shard_size=2, frames=3, progress=seen.append)
    assert _shard_shas(folder) == shas and sum(seen) == 3
    generate_sequences(data, "test", 1, small_world, seed=0, shard_size=2, frames=3)  # a split never shrinks
    assert len(SequenceShards(data, "test", verify=True)) == 3
    # the snapshot split of the same dataset folder is its own
    generate_split(data, "test", 1, small_world, seed=0)
    assert _shard_shas(folder) == shas
    with pytest.raises(DatasetError):
        first_sequences("val", 1, root=tmp_path, generate=False)


def _stamp(args: list[str], tmp_path: Path) -> subprocess.CompletedProcess:
    """Run this checkout's ``stamp`` (its cli/ as stamp_cli, its stamp_deploy)."""
    shim = tmp_path / "shim"
    if not shim.exists():
        shim.mkdir()
        (shim / "stamp_cli").symlink_to(ROOT / "cli")
    path = os.pathsep.join([str(ROOT), str(shim), os.environ.get("PYTHONPATH", "")])
    code = "from stamp_cli.main import run; run()"
    return subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, env={**os.environ, "PYTHONPATH": path}
    )


def test_cli_sequences_and_preview(tmp_path):
    root = tmp_path / "root"
    out = tmp_path / "timing.json"
    r = _stamp(
        ["world", "sequences", "--split", "test", "--count", "1", "--root", str(root), "--json", str(out)], tmp_path
    )
    assert r.returncode == 0, r.stderr + r.stdout
    timing = json.loads(out.read_text())
    assert timing["simulated_sequences"] == 1 and timing["frames"] == SEQUENCE_FRAMES
    assert timing["ms_per_capture"] > 0 and timing["ms_per_sequence"] > timing["ms_per_capture"]
    png = tmp_path / "seq.png"
    r = _stamp(
        ["world", "preview-sequence", "--split", "test", "--index", "0", "--root", str(root), "--frames", "0,3,6"]
        + ["--out", str(png)],
        tmp_path,
    )
    assert r.returncode == 0, r.stderr + r.stdout
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    r = _stamp(["world", "preview-sequence", "--split", "test", "--root", str(root), "--frames", "0,9"], tmp_path)
    assert r.returncode != 0 and "frames" in (r.stderr + r.stdout)


def test_the_one_behind_is_held():
    from stamp_deploy.world.sequence import plan_motion

    road = np.array([[0.0, 0.0, 100.0, 7.0, 0.0]])  # along x
    cars = np.array([[0.0, -1.75, 0.75, 4.5, 1.8, 1.5, 0.0], [6.0, -1.75, 0.75, 4.5, 1.8, 1.5, 0.0]])
    times = np.arange(7) * PERIOD_S
    held = 0
    for seed in range(20):
        velocity = plan_motion(cars, road, 0.0, times, np.random.default_rng(seed))
        assert velocity[1, 0] >= SPEED_MIN  # the one ahead drives on
        held += velocity[0, 0] == 0
        gap = (cars[1, 0] + velocity[1, 0] * times) - (cars[0, 0] + velocity[0, 0] * times)
        assert np.all(gap >= np.hypot(4.5, 1.8) + 0.3 - 1e-9)
    assert 0 < held < 20  # held exactly when it would catch up


def test_opv2v_scenario_of_a_sequence(sequences, tmp_path):
    import yaml

    from stamp_deploy.world.opv2v import list_frames, read_sequence, write_sequence

    seq = sequences[1]
    scenario = write_sequence(seq, tmp_path, "test")
    stamps = [ts for _, ts in list_frames(tmp_path, "test")]
    assert stamps == [f"{n * 100:06d}" for n in range(seq.num_frames)]
    frames = read_sequence(scenario, load_images=False)
    assert [s.timestamp for s in frames] == [n * 100 for n in range(seq.num_frames)]
    for n, got in enumerate(frames):
        want = seq.scene([n] * seq.num_agents)
        assert got.scene_id == want.scene_id
        np.testing.assert_array_equal(got.vehicle_ids, want.vehicle_ids)
        np.testing.assert_allclose(got.vehicles[:, :6], want.vehicles[:, :6], atol=1e-6)
        mine = {a.agent_id: a for a in want.agents}  # the reader orders the agents by their folders' ids
        assert sorted(mine) == [a.agent_id for a in got.agents]
        for g in got.agents:
            w = mine[g.agent_id]
            np.testing.assert_array_equal(g.lidar_pose, w.lidar_pose)
            np.testing.assert_array_equal(g.lidar, w.lidar)
    ego = int(seq.vehicle_ids[seq.agents[0]])
    doc = yaml.safe_load((scenario / str(ego) / "000300.yaml").read_text())
    assert doc["ego_speed"] == pytest.approx(np.hypot(*seq.velocity[seq.agents[0]]) * 3.6)
